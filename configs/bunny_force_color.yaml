# Experiment 1 with colour segmentation (`teleop-vf sim --config configs/bunny_force_color.yaml`):
# as bunny_force.yaml, but the regions of field_force_back.yaml are painted on the bunny (soft
# red, firm blue) and the field computation finds them in the camera's cloud by the colours'
# chromaticity (segment: color) instead of by their spheres, as the paper's Φ maps (p, c) to
# behaviours.
# World coordinates (z up, metres); field specs in the raw scan's (see diagrams/scenario.py).
simulation_duration: 6.0
# A 3 ms SAP plant (implicit: the contact stays stable), its output ports computed when read,
# the controller at 333 Hz (the iiwa's FRI runs at 1-5 ms) and the fixture filter at the same rate
# (every control step sees the fields' limits); the bunny's contact surface decimated to
# 2,000 triangles (the camera sees the scan). What each costs in fidelity: docs/simulation.md.
# `teleop-vf bench-sim` times it.
plant_config:
  time_step: 0.003
  discrete_contact_approximation: sap
  contact_model: hydroelastic_with_fallback
  use_sampled_output_ports: false
control_period: 0.003
# The safety monitor checks every plant step (see bunny_force.yaml).
safety: {period: 0.003}
fixture_period: 0.003
iiwa_positions: [0.0, 0.1, 0.0, -1.2, 0.0, 1.6, 0.0]
tool_start: [0.63, 0.062, 0.19]
bunny: {x: 0.6, y: 0.0, yaw_deg: 90.0, scale: 1.8, collision_triangles: 2000}
controller:
  force_gain: 0.05
  approach_speed: 0.03
  contact_threshold: 1.0
camera_enabled: true
camera_sees_robot: false
camera:
  name: scene
  width: 640
  height: 480
  renderer_name: vtk
  renderer_class: RenderEngineVtk
  rgb: true
  depth: true
  label: true
  X_PB:
    translation: [1.25, 0.0, 0.7]
    rotation: !Rpy {deg: [-131.743, 0.0, 90.0]}
cloud:
  period: 2.0
  depth_noise_std: 0.001
  seed: 0
  segment_by_label: true
fixture_fields:
  force: {spec: field_force_back.yaml, frame: scan, segment: color, color_tol: 0.2}
fixture:
  default_force: 5.0
  default_speed: 0.05
  max_speed: 0.1
operator:
  twists:
    - {t: 0.0, v: [0.0, 0.0, 0.0]}
    - {t: 1.2, v: [0.0, -0.025, 0.0]}
    - {t: 4.8, v: [0.0, 0.0, 0.0]}
assist:
  - {t: 0.0, assist: 0.0}
