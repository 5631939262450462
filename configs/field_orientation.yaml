# Tool axes on the bunny scan: upright (along −n) on the back, tilted 30° on the haunch with the
# tip leaning up (+y); the tilt is interpolated between them by Laplace's equation (the
# default), so the axis turns gradually. The upright region needs no direction.
regions:
  - {name: upright, select: {sphere: {center: [-0.015, 0.135, 0.04], radius: 0.02}}, tilt_deg: 0}
  - {name: lean, select: {sphere: {center: [0.02, 0.06, 0.05], radius: 0.02}}, tilt_deg: 30, direction: [0.0, 1.0, 0.0]}
field: orientation
diffusion: laplace       # laplace (default) | heat: how the tilt and its direction are interpolated
tilt_direction: regions  # default: toward the regions' directions; or {spec: FILE.yaml}
