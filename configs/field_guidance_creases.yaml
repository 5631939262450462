# configs/field_guidance.yaml with the creases a tool tip cannot follow as one more obstacle:
# the points where a sphere resting on the surface would hold another point deeper than the
# tolerance, widened by the margin (raw scan units: 0.011 is a 2 cm probe, twice the 1 cm tip,
# on the scenarios' bunny scaled 1.8x). The crease region yields to the other regions.
regions:
  - {name: hole, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.018}}, role: obstacle}
  - {name: goal, select: {sphere: {center: [0.04, 0.1, 0.035], radius: 0.016}}, role: target}
  - name: crease
    select: {crease: {tip_radius: 0.011, tolerance: 0.0003, margin: 0.003}}
    role: obstacle
field: guidance
cleaning: {voxel_size: 0.003}
