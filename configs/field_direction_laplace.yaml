# configs/field_direction.yaml's regions by the steady connection Laplace problem instead of one
# heat step: the smoothest field between the regions, turning gradually across the whole gap.
regions:
  - {name: back, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.02}}, direction: [1.0, 0.0, 0.0]}
  - {name: haunch, select: {sphere: {center: [0.02, 0.06, 0.05], radius: 0.02}}, direction: [0.0, 1.0, 0.0]}
field: direction
diffusion: laplace
