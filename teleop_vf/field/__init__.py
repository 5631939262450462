"""The surface-field core: from a point cloud and a field specification to diffused fields.

Clouds and their cleaning, kNN graphs, normals, the discrete Laplace–Beltrami operator and
tangent gradient, regions and boundaries, diffusion solvers, the fields themselves, queries.

Pure numerics: imports numpy, scipy, numba and the package's foundation modules
(:mod:`teleop_vf.arrays`) only — never another layer, never pydrake.
"""
