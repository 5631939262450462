# Experiment 2 in closed loop (`teleop-vf sim --config configs/bunny_guidance.yaml`): a guidance
# field with an obstacle in the middle of the bunny's back and a target towards the neck. The
# scripted operator starts near the rump and pushes straight at the obstacle (world −y), first
# with half assistance (α = 0.5: half its own push into the obstacle, half the flow around it),
# then with full assistance (α = 1), where the flow takes the tool around it to the target. The
# tool must never enter the obstacle.
simulation_duration: 6.5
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
  guidance: {spec: field_guidance_back.yaml, frame: scan}
fixture:
  default_force: 10.0
  default_speed: 0.03
  max_speed: 0.1
# The safety monitor's own limits (docs/safety.md), apart from the fixture's caps: a
# violation makes a protective stop, latched until the operator's enable cycles off and on.
safety:
  max_speed: 0.11
  max_force: 33.0
  joint_margin: 0.01
  on_stop: hold
  # Every plant step, with it: a check between two steps would make the plant solve its
  # contact once more for the contact force it reads.
  period: 0.003
operator:
  twists:
    - {t: 0.0, v: [0.0, 0.0, 0.0]}
    - {t: 1.2, v: [0.0, -0.03, 0.0]}
    - {t: 6.0, v: [0.0, 0.0, 0.0]}
assist:
  - {t: 0.0, assist: 0.5}
  - {t: 3.5, assist: 1.0}
