# Tool axes on the bunny's back for `teleop-vf sim --config configs/bunny_orientation.yaml` (raw
# scan coordinates, metres, y up; 1 scan unit = 1.8 world units in the scenarios): upright
# (along −n) near the rump, tilted 30° towards the neck with the tip leaning across the back
# (scan +z, world +x: away from the arm's base), 9 cm apart along the back; Laplace's equation
# interpolates the tilt over the free region between them.
regions:
  - {name: upright, select: {sphere: {center: [0.0193, 0.1301, 0.0151], radius: 0.01}}, tilt_deg: 0}
  - {name: lean, select: {sphere: {center: [-0.0307, 0.1256, 0.0151], radius: 0.01}}, tilt_deg: 30, direction: [0.0, 0.0, 1.0]}
field: orientation
cleaning: {voxel_size: 0.002}
