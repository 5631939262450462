"""Drake LeafSystems over the numerics in :mod:`teleop_vf` (installed as ``teleop_vf.systems``)."""
