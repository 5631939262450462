# The same regions interpolated by one heat step with t_D = c·h² (c = heat_time_factor): a local
# interpolation whose reach grows with c; far from both regions it blends them by proximity.
regions:
  - {name: soft, select: {sphere: {center: [0.035, 0.115, 0.03], radius: 0.022}}, value: 5.0}
  - {name: firm, select: {sphere: {center: [-0.065, 0.13, 0.035], radius: 0.02}}, value: 20.0}
field: heat
heat_time_factor: 100.0
