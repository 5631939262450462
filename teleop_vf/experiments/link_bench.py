"""``teleop-vf bench-link``: command → applied latency and the state rate of a station running at
real time, over zenoh on loopback, optionally under a flood of malformed commands.

It starts ``teleop-vf sim --operator zenoh`` in a subprocess (the simulation imports Drake, this
module does not), waits until the simulation runs, sends commands at 50 Hz for ``seconds`` and
reads the station's own measurement from ``diag.latency_ms`` (the sender's stamp to the poll that
hands the command to the simulation), the states it received and the simulation's real-time
factor. A flood client sends ``flood`` malformed commands a second meanwhile.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import dataclass

from teleop_vf.link.client import OperatorLink
from teleop_vf.link.protocol import Keys
from teleop_vf.link.session import SessionOptions, free_port, open_session


@dataclass(frozen=True)
class LinkBench:
    latency_median_ms: float | None
    latency_p99_ms: float | None
    commands: int
    rejected: int
    flood_sent: int
    states_per_sim_second: float
    realtime_line: str

    def to_markdown(self, command: str) -> str:
        med = "n/a" if self.latency_median_ms is None else f"{self.latency_median_ms:.1f} ms"
        p99 = "n/a" if self.latency_p99_ms is None else f"{self.latency_p99_ms:.1f} ms"
        return (
            f"- command: `{command}`\n"
            f"- command → applied: median {med}, p99 {p99} over {self.commands} commands\n"
            f"- flood: {self.flood_sent} malformed messages sent, {self.rejected} rejected\n"
            f"- states received: {self.states_per_sim_second:.1f} per simulated second\n"
            f"- simulation: {self.realtime_line}"
        )


def run_link_bench(config: str, seconds: float = 10.0, flood: int = 0) -> LinkBench:
    """Measure as described in the module docstring; ``flood`` messages per second (0: none)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleop_vf",
            "sim",
            "--config",
            config,
            "--operator",
            "zenoh",
            "--listen",
            endpoint,
            "--duration",
            str(seconds + 6.0),
            "--no-meshcat",
            "--realtime",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    sent = [0]
    stop = threading.Event()

    def flooder() -> None:
        with open_session(SessionOptions(connect=(endpoint,))) as session:
            pub = session.declare_publisher(Keys().cmd)
            t0 = time.monotonic()
            while not stop.is_set():
                pub.put(b'{"seq": "junk"}')
                sent[0] += 1
                ahead = sent[0] / flood - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)

    try:
        with (
            open_session(SessionOptions(connect=(endpoint,), lease_ms=1000)) as session,
            OperatorLink(session, operator="bench") as link,
        ):
            if not link.wait_for_station(60.0):
                raise RuntimeError("the station did not come up")
            while (st := link.latest_state()) is None or st["t"] < 1.0:
                time.sleep(0.01)
            thread = threading.Thread(target=flooder) if flood > 0 else None
            if thread:
                thread.start()
            states: set[float] = set()
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                link.send([0.0, 0.0, 0.0], enable=True)
                st = link.latest_state()
                if st is not None:
                    states.add(st["t"])
                time.sleep(0.02)
            diag = link.latest_diag() or {}
            stop.set()
            if thread:
                thread.join()
        out, _ = sim.communicate(timeout=120)
    finally:
        stop.set()
        if sim.poll() is None:
            sim.kill()
    lat = diag.get("latency_ms") or {}
    span = (max(states) - min(states)) if len(states) > 1 else float("nan")
    line = next((x for x in out.splitlines() if "real-time factor" in x), "no summary line")
    return LinkBench(
        latency_median_ms=lat.get("median"),
        latency_p99_ms=lat.get("p99"),
        commands=int(lat.get("count") or 0),
        rejected=int(diag.get("rejected") or 0),
        flood_sent=sent[0],
        states_per_sim_second=len(states) / span if span == span and span > 0 else 0.0,
        realtime_line=line,
    )
