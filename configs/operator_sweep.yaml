# A scripted operator for `teleop-vf operator script configs/operator_sweep.yaml`: settle in
# contact, sweep 7 cm along the bunny's back (world +y, towards the tail) with half assistance,
# pause, come back with full assistance, then let go. Format: see teleop_vf/link/operator_tools.py.
rate_hz: 50
steps:
  - {duration: 1.0, linear: [0.0, 0.0, 0.0], enable: true, assist: 0.5}    # settle at the setpoint
  - {duration: 2.8, linear: [0.0, 0.025, 0.0], enable: true, assist: 0.5}  # sweep +y
  - {duration: 0.5, linear: [0.0, 0.0, 0.0], enable: true}                 # pause, in contact
  - {duration: 2.8, linear: [0.0, -0.025, 0.0], enable: true, assist: 1.0} # back, full assistance
  - {duration: 0.5, enable: false}                                         # deadman released: hold
