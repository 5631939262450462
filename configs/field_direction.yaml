# Directions on the Stanford bunny scan (raw scan coordinates, metres, y up): stroke along the
# back (head to tail, +x) and up the haunch (+y). Each direction is
# projected onto every region point's tangent plane and carried over the free surface by the
# vector heat method; where the two meet the field turns from one to the other.
regions:
  - {name: back, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.02}}, direction: [1.0, 0.0, 0.0]}
  - {name: haunch, select: {sphere: {center: [0.02, 0.06, 0.05], radius: 0.02}}, direction: [0.0, 1.0, 0.0]}
field: direction
diffusion: heat          # heat (default): one heat step, t_D = c·h²; laplace: the steady field
heat_time_factor: 1.0
