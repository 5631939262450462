# The regions of field_force_back.yaml found by colour, on a cloud of the bunny painted with them
# (what `segment: color` in configs/bunny_force_color.yaml derives): the soft patch painted red
# gets 5 N, the firm one painted blue 20 N. `space: chroma` compares chromaticities
# (r, g, b) / (r + g + b), which shading leaves unchanged, within `tol` (0–1).
regions:
  - {name: soft, select: {color: [220, 40, 40], space: chroma, tol: 0.2}, value: 5.0}
  - {name: firm, select: {color: [40, 80, 220], space: chroma, tol: 0.2}, value: 20.0}
field: laplace
cleaning: {voxel_size: 0.002}
