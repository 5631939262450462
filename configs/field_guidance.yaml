# Experiment 2 of the paper on the bunny: an obstacle on the back that the tool must never enter
# and a target on the rump; the guidance flow leads to the target around the obstacle.
regions:
  - {name: hole, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.018}}, role: obstacle}
  - {name: goal, select: {sphere: {center: [0.04, 0.1, 0.035], radius: 0.016}}, role: target}
field: guidance
# A depth camera's noise (σ up to 2 mm) is of the order of the point spacing: averaging the points
# of 3 mm voxels brings it well below, as a robot's tool tip (about 1 cm) would not resolve more.
cleaning: {voxel_size: 0.003}
