"""The control law: the virtual fixture and the hybrid force/motion law, in pure numerics.

:mod:`~teleop_vf.control.fixture` turns the operator's command and the fixture fields at the
contact point into a tangential velocity and a normal-force setpoint;
:mod:`~teleop_vf.control.admittance` turns those into joint setpoints for the arm;
:mod:`~teleop_vf.control.safety` is the independent safety monitor's configuration and check.

Imports :mod:`teleop_vf.field` and the foundation modules only — never pydrake.
"""
