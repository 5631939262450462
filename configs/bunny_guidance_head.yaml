# Experiment 2's guidance field from a start on the bunny's head (`teleop-vf sim --config
# configs/bunny_guidance_head.yaml`): the flow's way to the target leads over the crease between
# the head and the back, a concavity the 1 cm tip cannot follow. The operator only holds the
# deadman (α = 1). Without the fixture's crease guard (`fixture: {crease_guard: false}`) the
# tip bounced there at up to 203 N (max_force is 30 N); with it the guard's obstacle cuts the
# head off from the target on the camera's view, and the tool stays on the head, under 15 N.
simulation_duration: 4.0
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
tool_start: [0.6109, -0.0703, 0.2473]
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
  guidance: {spec: field_guidance_back.yaml, frame: scan}
fixture:
  default_force: 10.0
  default_speed: 0.03
  max_speed: 0.1
operator:
  twists:
    - {t: 0.0, v: [0.0, 0.0, 0.0]}
assist:
  - {t: 0.0, assist: 1.0}
