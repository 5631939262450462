"""Scenario dataclasses and the diagram builder (installed as ``teleop_vf.diagrams``)."""
