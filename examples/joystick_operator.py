"""A joystick-like operator drives `teleop-vf sim --operator zenoh` over a real zenoh link; the
station's own `state` and `diag` streams are recorded and its promises measured (docs/safety.md).

    .venv/bin/python examples/joystick_operator.py --config configs/bunny_force.yaml \
        --mode random --seconds 40 --seed 1 --out runs/force-1

Modes:
  random   smooth random world-frame horizontal velocities up to --vmax (8 cm/s), every 3-6 s
           a 1 s silence (nothing sent: the watchdog must hold) or a 1 s deadman release;
  minimal  after contact, world +x at 2 cm/s for 3 s, then stop sending (hold) for --hold s.

The operator sends at 50 Hz (wall clock); its timeline (drive durations, silences, deadman
releases, the joystick's filter) runs on the station's clock (the newest state's t, --clock sim,
the default: runs compare across machines of different speed) or on the wall clock (--clock wall). The station is started as a
subprocess and stopped with SIGTERM (its report: log.npz at 100 Hz). Output in --out:
states.jsonl (every state message, with its arrival time), summary.json, station.log.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from teleop_vf.link.client import OperatorLink
from teleop_vf.link.protocol import Keys, decode_diag, decode_state
from teleop_vf.link.session import SessionOptions, free_port, open_session

RATE = 50.0


class Recorder:
    """Every state message and the newest diag (FIFO callbacks: the operator has no pydrake)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.states: list[dict] = []
        self.diag: dict = {}
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(keys.state, self._on)
        self.diag_sub = session.declare_subscriber(keys.diag, self._on_diag)

    def _on_diag(self, sample) -> None:
        try:
            d = decode_diag(sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.diag = d

    def _on(self, sample) -> None:
        try:
            s = decode_state(sample.payload.to_bytes())
        except Exception:
            return
        s["_arrival"] = time.monotonic()
        with self.lock:
            self.states.append(s)

    def latest(self) -> dict | None:
        with self.lock:
            return self.states[-1] if self.states else None


class Joystick:
    """Smooth random horizontal velocity: a first-order filter (tau) towards a random target in
    the disc of radius vmax, the target renewed every 0.7-2 s."""

    def __init__(self, rng: np.random.Generator, vmax: float, tau: float = 0.4) -> None:
        self.rng, self.vmax, self.tau = rng, vmax, tau
        self.v = np.zeros(2)
        self.target = self._draw()
        self.next_target = 0.0

    def _draw(self) -> np.ndarray:
        r = self.vmax * math.sqrt(self.rng.uniform(0.3, 1.0))
        a = self.rng.uniform(0, 2 * math.pi)
        return r * np.array([math.cos(a), math.sin(a)])

    def step(self, t: float, dt: float) -> np.ndarray:
        if t >= self.next_target:
            self.target = self._draw()
            self.next_target = t + self.rng.uniform(0.7, 2.0)
        self.v += (dt / self.tau) * (self.target - self.v)
        n = np.linalg.norm(self.v)
        if n > self.vmax:
            self.v *= self.vmax / n
        return self.v.copy()


def settle(link: OperatorLink, rec: Recorder, timeout: float, steady: float = 0.5) -> bool:
    """Deadman held, zero velocity, until the station reports contact for `steady` sim s."""
    start, since, k = time.monotonic(), None, 0
    while time.monotonic() - start < timeout:
        s = rec.latest()
        if s is not None and s["contact"]:
            since = s["t"] if since is None else since
            if s["t"] - since >= steady:
                return True
        else:
            since = None
        link.send((0.0, 0.0, 0.0), enable=True, assist=0.0)
        k += 1
        time.sleep(max(0.0, start + k / RATE - time.monotonic()))
    return False


def play_random(link, seconds, rng, vmax, events_log, clock):
    joy = Joystick(rng, vmax)
    start, wall_start = clock(), time.monotonic()
    next_event = rng.uniform(3, 6)
    event_end, event_kind = -1.0, None
    k, last = 0, 0.0
    while True:
        t = clock() - start
        dt, last = max(t - last, 0.0), t
        if t >= seconds:
            break
        if event_kind is None and t >= next_event:
            event_kind = "silence" if rng.uniform() < 0.5 else "deadman"
            event_end = t + 1.0
            events_log.append({"t": t, "kind": event_kind})
        if event_kind is not None and t >= event_end:
            event_kind = None
            next_event = t + rng.uniform(3, 6)
        v = joy.step(t, dt)
        if event_kind == "silence":
            pass
        elif event_kind == "deadman":
            link.send((0.0, 0.0, 0.0), enable=False)
        else:
            link.send((float(v[0]), float(v[1]), 0.0), enable=True, assist=None)
        k += 1
        time.sleep(max(0.0, wall_start + k / RATE - time.monotonic()))


def play_minimal(link, drive_s, speed, hold_s, events_log, clock):
    start, wall_start = clock(), time.monotonic()
    k = 0
    while clock() - start < drive_s:
        link.send((speed, 0.0, 0.0), enable=True, assist=None)
        k += 1
        time.sleep(max(0.0, wall_start + k / RATE - time.monotonic()))
    events_log.append({"t": drive_s, "kind": "stop_sending"})
    t0 = clock()
    while clock() - t0 < hold_s:
        time.sleep(0.02)


def hold_spans(states: list[dict]) -> list[tuple[int, int]]:
    """Index ranges [a, b) of consecutive states with hold true."""
    spans, a = [], None
    for i, s in enumerate(states):
        if s["hold"] and a is None:
            a = i
        elif not s["hold"] and a is not None:
            spans.append((a, i))
            a = None
    if a is not None:
        spans.append((a, len(states)))
    return spans


def measure(states: list[dict], max_speed=0.10, max_force=30.0, settle_time=0.3) -> dict:
    """The promises on the state stream from first contact on."""
    first = next((i for i, s in enumerate(states) if s["contact"]), None)
    if first is None:
        return {"error": "never in contact"}
    S = states[first:]
    t = np.array([s["t"] for s in S])
    p = np.array([s["tool_position"] for s in S])
    v = np.array([s["tool_velocity"] for s in S])
    f = np.array([s["normal_force"] for s in S])
    speed = np.linalg.norm(v, axis=1)
    region = [s["region"] for s in S]
    holding = np.array([s["hold"] for s in S])
    contact = np.array([s["contact"] for s in S])
    out = {
        "states": len(S),
        "sim_seconds": float(t[-1] - t[0]),
        "max_speed": float(speed.max()),
        "states_over_speed_10pct": int((speed > 1.1 * max_speed).sum()),
        "max_force": float(f.max()),
        "states_over_force_10pct": int((f > 1.1 * max_force).sum()),
        "crease_states": int(sum(r == "crease" for r in region)),
        "scan_edge_states": int(sum(r == "scan_edge" for r in region)),
        "stopped_states": int(sum(bool(s.get("protective_stop")) for s in S)),
        "regions": {r: region.count(r) for r in set(map(str, region))},
        "contact_fraction_driving": float(contact[~holding].mean()) if (~holding).any() else None,
        "contact_fraction": float(contact.mean()),
        "max_z_speed": float(np.abs(v[:, 2]).max()),
    }
    drifts, hold_speeds, first_second = [], [], []
    for a, b in hold_spans(S):
        ts = t[a:b]
        if len(ts) < 2:
            continue
        t0 = ts[0]
        after = np.flatnonzero(ts >= t0 + settle_time)
        if len(after):
            ref = p[a + after[0]]
            drifts.append(float(np.linalg.norm(p[a + after] - ref, axis=1).max()))
            hold_speeds.append(float(speed[a + after].max()))
        one = np.flatnonzero(ts <= t0 + 1.0)
        first_second.append(float(np.linalg.norm(p[a + one[-1]] - p[a])))
    out["holds"] = len(drifts)
    out["max_hold_drift"] = max(drifts) if drifts else None
    out["max_hold_speed"] = max(hold_speeds) if hold_speeds else None
    out["hold_drifts"] = drifts
    out["hold_speeds"] = hold_speeds
    out["max_move_first_second_of_hold"] = max(first_second) if first_second else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--station-python", default=sys.executable)
    ap.add_argument("--repo", default=".", help="where configs/ is (station cwd)")
    ap.add_argument("--config", default="configs/bunny_force.yaml")
    ap.add_argument("--mode", choices=("random", "minimal"), default="random")
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--vmax", type=float, default=0.08)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hold", type=float, default=8.0, help="minimal: seconds of silence")
    ap.add_argument("--speed", type=float, default=0.02, help="minimal: drive speed")
    ap.add_argument("--drive", type=float, default=3.0, help="minimal: drive seconds")
    ap.add_argument(
        "--clock",
        choices=("sim", "wall"),
        default="sim",
        help="operator time: the station's (state t) or the wall clock",
    )
    ap.add_argument("--out", required=True)
    ap.add_argument("--extra", nargs="*", default=[], help="extra args for teleop-vf sim")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cmd = [
        args.station_python, "-m", "teleop_vf", "sim", "--config", args.config,
        "--operator", "zenoh", "--no-meshcat", "--listen", endpoint,
        "--report", str(out.resolve() / "report"), *args.extra,
    ]  # fmt: skip
    log = open(out / "station.log", "w")
    wall0 = time.monotonic()
    station = subprocess.Popen(cmd, cwd=args.repo, stdout=log, stderr=subprocess.STDOUT)
    events: list[dict] = []
    rng = np.random.default_rng(args.seed)
    result: dict = {"command": " ".join(cmd), "mode": args.mode, "seed": args.seed}
    try:
        with open_session(SessionOptions(connect=(endpoint,), lease_ms=1000)) as session:
            keys = Keys()
            rec = Recorder(session, keys)
            link = OperatorLink(session, keys, "joystick")
            if not link.wait_for_station(180.0):
                raise RuntimeError("station did not appear")
            if not settle(link, rec, 120.0):
                raise RuntimeError("no contact")
            result["contact_wall"] = time.monotonic() - wall0
            t_start = rec.latest()["t"]
            if args.clock == "sim":

                def clock():
                    return rec.latest()["t"]
            else:
                clock = time.monotonic
            if args.mode == "random":
                play_random(link, args.seconds, rng, args.vmax, events, clock)
            else:
                play_minimal(link, args.drive, args.speed, args.hold, events, clock)
            link.send((0.0, 0.0, 0.0), enable=False)
            time.sleep(1.5)  # (diag is 1 Hz of simulated time)
            with rec.lock:
                states = list(rec.states)
                diag = dict(rec.diag)
            link.close()
    finally:
        station.send_signal(signal.SIGTERM)
        try:
            station.wait(timeout=120)
        except subprocess.TimeoutExpired:
            station.kill()
        log.close()
    result["events"] = events
    result["sim_start"] = t_start
    with open(out / "states.jsonl", "w") as fh:
        for s in states:
            fh.write(json.dumps(s) + "\n")
    result.update(measure([s for s in states if s["t"] >= t_start - 0.6]))
    result["protective_stops"] = diag.get("protective_stops", {})
    result["realtime_factor"] = diag.get("realtime_factor")
    (out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    keep = ("max_speed", "max_force", "crease_states", "scan_edge_states", "max_hold_drift",
            "max_hold_speed", "max_move_first_second_of_hold", "contact_fraction_driving",
            "protective_stops", "sim_seconds")  # fmt: skip
    print(json.dumps({k: result.get(k) for k in keep}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
