# Regions by an integer per-point label (a PLY 'label' property or NPZ 'labels'), e.g. from a
# segmentation network or an annotation tool.
regions:
  - {name: soft, select: {label: 1}, value: 5.0}
  - {name: firm, select: {label: 2}, value: 20.0}
field: laplace
