"""Shared pytest configuration: hypothesis profiles.

``ci`` (selected when the environment variable CI is set) is deterministic and has no per-example
deadline, so a slow CI machine neither flakes nor finds different examples from run to run;
``dev`` keeps hypothesis' randomised search for local runs.
"""

import os

from hypothesis import settings

settings.register_profile("ci", deadline=None, derandomize=True, max_examples=50)
settings.register_profile("dev", deadline=None, max_examples=25)
settings.load_profile("ci" if os.environ.get("CI") else "dev")
