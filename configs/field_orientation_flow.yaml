# Tool axes that lean along another field: 20° around the guidance target of
# configs/field_guidance.yaml, upright around its obstacle, each axis tilted toward the guidance
# flow there (tilt_direction names a guidance or direction spec, relative to this file; both are
# computed on one cleaned cloud, so their cleaning must agree). Where the flow stops (inside
# the target) the tilt fades to upright.
regions:
  - {name: upright, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.018}}, tilt_deg: 0}
  - {name: lean, select: {sphere: {center: [0.04, 0.1, 0.035], radius: 0.016}}, tilt_deg: 20}
field: orientation
tilt_direction: {spec: field_guidance.yaml}
cleaning: {voxel_size: 0.003}
