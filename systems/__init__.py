"""Drake LeafSystems over the numerics in :mod:`teleop_vf` (installed as ``teleop_vf.systems``).

- :mod:`.controller` — :class:`HybridForceMotionController` (admittance force/motion control of
  the iiwa) and :class:`ContactForceSensor` (the tool's contact force from ContactResults);
- :mod:`.camera` — :class:`CloudAcquisition` (RGB-D images → world-frame point clouds);
- :mod:`.setpoint_schedule` — :class:`SetpointScheduleSource` (timed setpoints with mesh normals);
- :mod:`.fixture` — :class:`FixtureFilter` (the virtual fixture between operator and controller);
- :mod:`.scripted_operator`, :mod:`.zenoh_source` — the operator: a script, or the zenoh link;
- :mod:`.fields`, :mod:`.visualization` — the fields off the loop, and their Meshcat views.
"""

from .camera import CloudAcquisition, CloudAcquisitionConfig
from .controller import ContactForceSensor, HybridForceMotionController
from .setpoint_schedule import SetpointScheduleSource

__all__ = [
    "CloudAcquisition",
    "CloudAcquisitionConfig",
    "ContactForceSensor",
    "HybridForceMotionController",
    "SetpointScheduleSource",
]
