"""Shared pytest configuration: hypothesis profiles and the lanes of a parallel run.

``ci`` (selected when the environment variable CI is set) is deterministic and has no per-example
deadline, so a slow CI machine neither flakes nor finds different examples from run to run;
``dev`` keeps hypothesis' randomised search for local runs.

``./run test`` runs pytest-xdist workers with ``--dist loadgroup``. Each test module is one group
(its module-scoped fixtures are computed once), and the modules that run the station — Drake
simulations paced at real time, operator and station processes — share one group, so one
worker runs them one after another: no two simulations share the cores, and the real-time and
wall-clock checks see the load of one simulation beside the other workers' pure tests.
"""

import os

import pytest
from hypothesis import settings

settings.register_profile("ci", deadline=None, derandomize=True, max_examples=50)
settings.register_profile("dev", deadline=None, max_examples=25)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

#: The test modules that run the station or its processes: one lane (see the module docstring).
STATION_MODULES = frozenset(
    {
        "test_creases",
        "test_demo",
        "test_robot_experiments",
        "test_station",
        "test_stress",
        "test_teleop",
    }
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Put every test in its xdist group: its module's, or the station's lane."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        module = item.path.stem
        item.add_marker(pytest.mark.xdist_group("station" if module in STATION_MODULES else module))
