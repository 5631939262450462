"""teleop_vf: diffusion-based virtual fixtures for shared-control teleoperation on surfaces.

The package root holds pure numerics, the fixture control law and the operator protocol; it never
imports pydrake. Drake systems live in :mod:`teleop_vf.systems`, diagrams in :mod:`teleop_vf.diagrams`.
"""

__version__ = "0.1.0"
