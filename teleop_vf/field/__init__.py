"""The surface-field core: from a point cloud and a field specification to diffused fields.

Clouds, their cleaning and denoising, kNN graphs, normals, the discrete Laplace–Beltrami
operator and tangent gradient, regions and boundaries, diffusion solvers, the fields themselves
(the guidance flow with its barrier near obstacles), queries.

Pure numerics: imports numpy, scipy and numba, the file-format libraries (PyYAML for specs,
plyfile and open3d for clouds, cvxopt's CHOLMOD when installed) and the package's foundation
modules (:mod:`teleop_vf.arrays`, :mod:`teleop_vf.errors`, :mod:`teleop_vf.timing`) — never
another layer, never pydrake.
"""

import numba

# OpenMP first: thread-safe, and present wherever the numerical wheels run (libgomp); the TBB
# layer is tried only after it, so an old system TBB does not warn on every start. Set here, as
# every module with parallel kernels lives in this package or imports it.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]
