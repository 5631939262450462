# The station for the tests and a first look: the tool starts 1.5 cm above the bunny's back,
# approaches along the normal, settles at 5 N, then sweeps 7 cm along the back (towards the
# tail, world +y) while the force setpoint ramps from 5 to 20 N. Coordinates are world (z up,
# metres, the iiwa's base at the origin); field specs use the raw scan's (see diagrams/scenario.py).
simulation_duration: 4.5
plant_config:
  time_step: 0.001
  discrete_contact_approximation: sap
  contact_model: hydroelastic_with_fallback
iiwa_positions: [0.0, 0.1, 0.0, -1.2, 0.0, 1.6, 0.0]
tool_start: [0.63, 0.0, 0.19]
bunny: {x: 0.6, y: 0.0, yaw_deg: 90.0, scale: 1.8}
controller:
  force_gain: 0.05
  approach_speed: 0.03
  contact_threshold: 1.0
camera_enabled: true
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
  period: 1.0
  depth_noise_std: 0.001
  seed: 0
  segment_by_label: true
fields:
  - {spec: field_force.yaml, frame: scan}
operator:
  twists:
    - {t: 0.0, v: [0.0, 0.0, 0.0]}
    - {t: 1.0, v: [0.0, 0.025, 0.0]}
    - {t: 3.8, v: [0.0, 0.0, 0.0]}
  force:
    - {t: 0.0, f: 5.0}
    - {t: 1.0, f: 5.0}
    - {t: 3.8, f: 20.0}
