# Geodesic distance along the surface to the marked regions (heat method), e.g. for a speed
# limit that grows with the distance from a fragile spot. Regions need no value or role.
regions:
  - {name: fragile, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.02}}}
field: distance
