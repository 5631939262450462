# Guidance on the bunny's back for configs/bunny_guidance.yaml (raw scan coordinates): an obstacle
# in the middle of the back that the tool must never enter and a target towards the neck; the
# flow leads around the obstacle to the target.
regions:
  - {name: hole, select: {sphere: {center: [-0.0057, 0.1312, 0.0151], radius: 0.0067}}, role: obstacle}
  - {name: goal, select: {sphere: {center: [-0.0307, 0.1256, 0.0151], radius: 0.0083}}, role: target}
field: guidance
cleaning: {voxel_size: 0.002}
