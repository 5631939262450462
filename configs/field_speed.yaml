# A tangential-speed field on the bunny's back for configs/bunny_speed.yaml (raw scan
# coordinates): slow (1 cm/s) near the rump, fast (3 cm/s) towards the neck, interpolated by
# Laplace's equation in between. Values are speeds in m/s.
regions:
  - {name: slow, select: {sphere: {center: [0.0193, 0.1301, 0.0151], radius: 0.01}}, value: 0.01}
  - {name: fast, select: {sphere: {center: [-0.0307, 0.1256, 0.0151], radius: 0.01}}, value: 0.03}
field: laplace
cleaning: {voxel_size: 0.002}
