# Experiment 1 of the paper on the Stanford bunny scan (coordinates of manipulation's
# bun_zipper_res2.ply, metres, y up): a soft region pressed with 5 N and a firm one with 20 N;
# Laplace's equation interpolates the force over the free region.
regions:
  - {name: soft, select: {sphere: {center: [0.035, 0.115, 0.03], radius: 0.022}}, value: 5.0}
  - {name: firm, select: {sphere: {center: [-0.065, 0.13, 0.035], radius: 0.02}}, value: 20.0}
field: laplace
