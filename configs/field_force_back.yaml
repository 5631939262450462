# Two force regions on the bunny's back for `teleop-vf sim --config configs/bunny_force.yaml`
# (raw scan coordinates, metres, y up; 1 scan unit = 1.8 world units in the scenarios): a soft
# patch near the rump pressed with 5 N and a firm one towards the neck with 20 N, 9 cm apart
# along the back; Laplace's equation interpolates the force over the free region between them.
regions:
  - {name: soft, select: {sphere: {center: [0.0193, 0.1301, 0.0151], radius: 0.01}}, value: 5.0}
  - {name: firm, select: {sphere: {center: [-0.0307, 0.1256, 0.0151], radius: 0.01}}, value: 20.0}
field: laplace
cleaning: {voxel_size: 0.002}
