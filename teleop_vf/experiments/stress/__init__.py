"""``teleop-vf stress``: drive a station over the real zenoh link with randomized and adversarial
operators and check, from the station's own ``state`` stream, that it keeps its promises (speed
and force caps, forbidden regions, the scan's edge, holds, contact while driving).

- :mod:`.promises`: the limits a scenario promises and the figures of a recorded state stream;
- :mod:`.operators`: the operators, deterministic per seed, on the station's clock;
- :mod:`.runner`: one run: a ``teleop-vf sim --operator zenoh`` process, an operator, a record;
- :mod:`.report`: the markdown tables, ``summary.json`` and a plot per run.

Pure (no pydrake): the station runs in a process of its own.
"""
