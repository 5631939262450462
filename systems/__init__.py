"""Drake LeafSystems over the numerics in :mod:`teleop_vf` (installed as ``teleop_vf.systems``).

- :mod:`.controller` — :class:`HybridForceMotionController` (admittance force/motion control of
  the iiwa) and :class:`ContactForceSensor` (the tool's contact force from ContactResults);
- :mod:`.camera` — :class:`CloudAcquisition` (RGB-D images → world-frame point clouds);
- :mod:`.script` — :class:`ScriptedCommandSource` (a timed operator script with mesh normals).
"""

from .camera import CloudAcquisition, CloudAcquisitionConfig
from .controller import ContactForceSensor, HybridForceMotionController
from .script import ScriptedCommandSource

__all__ = [
    "CloudAcquisition",
    "CloudAcquisitionConfig",
    "ContactForceSensor",
    "HybridForceMotionController",
    "ScriptedCommandSource",
]
