# Regions by colour, as the paper's Φ maps (p, c) to behaviours: points painted red get 5 N,
# points painted blue 20 N (RGB 0–255, Euclidean tolerance).
regions:
  - {name: soft, select: {color: [255, 0, 0], tol: 60}, value: 5.0}
  - {name: firm, select: {color: [0, 0, 255], tol: 60}, value: 20.0}
field: laplace
cleaning: {voxel_size: 0.002, outlier_neighbors: 16, outlier_std_ratio: 2.5}
