"""The ``teleop-vf`` command line, on top of every layer (:func:`main`)."""

from teleop_vf.cli.main import main

__all__ = ["main"]
