# Stroke directions on the bunny's back for `teleop-vf sim --config configs/bunny_stroke.yaml`
# (raw scan coordinates, metres, y up; 1 scan unit = 1.8 world units in the scenarios): along
# the back near the rump (scan x, world y) and slanted 30° off it towards the neck, 9 cm apart
# along the back where the arm works; the vector heat method carries them over the free region
# between, turning from one to the other. A stroke is a line, but the field diffuses vectors:
# both are given with the same sense (towards the rump), else they would cancel where they meet.
# A tool stroking from the rump to the neck drifts to scan +z (world +x) along the slant.
regions:
  - {name: along, select: {sphere: {center: [0.0193, 0.1301, 0.0151], radius: 0.01}}, direction: [1.0, 0.0, 0.0]}
  - {name: slant, select: {sphere: {center: [-0.0307, 0.1256, 0.0151], radius: 0.01}}, direction: [1.0, 0.0, -0.577]}
field: direction
cleaning: {voxel_size: 0.002}
