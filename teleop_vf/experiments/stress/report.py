"""The stress report: each run's promises judged on its record (:func:`evaluate`), a markdown row
and a plot per run, a summary table over the runs of each scenario and operator, and
``summary.json``."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .promises import (
    Figures,
    Limits,
    Promise,
    StateTrace,
    link_promises,
    measure,
    promises,
)
from .runner import RunRecord

__all__ = ["RunResult", "evaluate", "plot_run", "run_table", "summary_json", "summary_table"]


@dataclass(frozen=True)
class RunResult:
    """One run judged: its figures (None if it failed before playing), its promises, and where
    its files are."""

    scenario: str
    operator: str
    run: int
    limits: Limits
    figures: Figures | None
    promises: tuple[Promise, ...]
    folder: str
    wall: float
    error: str | None = None

    @property
    def broken(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.promises if not p.held)

    @property
    def held(self) -> bool:
        return not self.broken


def _counters(diags: Sequence[Mapping[str, Any]], key: str, t0: float) -> dict[str, int] | None:
    """The growth of a ``diag`` counter mapping from the last report before ``t0`` to the last
    one (None when the station reports no such counters)."""
    if not diags or not isinstance(diags[-1].get(key), Mapping):
        return None
    before = [d for d in diags if float(d.get("t", 0.0)) < t0 and isinstance(d.get(key), Mapping)]
    base = before[-1][key] if before else {}
    return {
        str(k): int(v) - int(base.get(k, 0))
        for k, v in diags[-1][key].items()
        if isinstance(v, (int, float)) and int(v) - int(base.get(k, 0))
    }


def evaluate(record: RunRecord, limits: Limits, folder: str = "") -> RunResult:
    """The figures and promises of one run's record (see :mod:`.promises`)."""
    scenario = Path(record.config).stem
    if record.error is not None or not math.isfinite(record.t_start):
        failed = Promise("run", record.error or "did not play", "completed", False)
        return RunResult(
            scenario, record.operator, record.run, limits, None, (failed,), folder, record.wall,
            record.error,
        )  # fmt: skip
    trace = StateTrace.from_states(record.states).since(record.t_start)
    stops = _counters(record.diags, "protective_stops", record.t_start)
    figures = measure(trace, limits, stops)
    steps = _counters(record.diags, "fixture_steps", record.t_start)
    if steps is not None:
        figures = replace(figures, fixture_steps=steps)
    counted = _counters(record.diags, "rejected_by_reason", record.t_start) or {}
    judged = promises(figures, limits) + link_promises(
        record.provoked, counted, record.station_alive, record.exit_code
    )
    return RunResult(
        scenario, record.operator, record.run, limits, figures, judged, folder, record.wall
    )


def _f(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    if value is None:
        return "–"
    return f"{scale * value:.{digits}f}"


def _stops(stops: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(stops.items())) or "0"


ROW_HEADER = (
    "| scenario | operator | run | sim s | largest speed, m/s | states over speed cap +10 % | "
    "largest normal force, N | states over force cap +10 % | forbidden states | off-scan "
    "states | hold drift, mm | hold speed, mm/s | contact while driving | protective stops | "
    "rejections | broken |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def _row(r: RunResult) -> str:
    f = r.figures
    if f is None:
        return (
            f"| {r.scenario} | {r.operator} | {r.run} | – | – | – | – | – | – | – | – | – | – | "
            f"– | – | run failed: {r.error} |"
        )
    rejections = next((p.figure for p in r.promises if p.name == "rejections"), "–")
    contact = "–" if f.contact_driving is None else f"{100 * f.contact_driving:.1f} %"
    return (
        f"| {r.scenario} | {r.operator} | {r.run} | {f.seconds:.1f} | {_f(f.max_speed)} | "
        f"{f.over_speed} | {_f(f.max_force, digits=1)} | {f.over_force} | {f.forbidden} | "
        f"{f.off_scan} | {_f(f.hold_drift, 1e3, 2)} | {_f(f.hold_speed, 1e3, 1)} | {contact} | "
        f"{_stops(f.stops)} | {rejections} | {', '.join(r.broken) or 'none'} |"
    )


def run_table(results: Sequence[RunResult]) -> str:
    """A markdown table with a row per run."""
    return "\n".join([ROW_HEADER, *(_row(r) for r in results)])


def _worst(values: Sequence[float | None], pick=max) -> float | None:
    vs = [v for v in values if v is not None]
    return pick(vs) if vs else None


SUMMARY_HEADER = (
    "| scenario | operator | runs | runs broken | largest speed, m/s | states over speed cap "
    "+10 % | largest normal force, N | states over force cap +10 % | forbidden states | "
    "off-scan states | largest hold drift, mm | largest hold speed, mm/s | least contact while "
    "driving | protective stops | broken promises |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def summary_table(results: Sequence[RunResult]) -> str:
    """A markdown table over the runs of each scenario and operator: the worst figure of each
    promise, the counts summed."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.scenario, r.operator), []).append(r)
    rows = [SUMMARY_HEADER]
    for (scenario, operator), rs in groups.items():
        fs = [r.figures for r in rs if r.figures is not None]
        stops: dict[str, int] = {}
        for f in fs:
            for k, v in f.stops.items():
                stops[k] = stops.get(k, 0) + v
        broken: dict[str, int] = {}
        for r in rs:
            for name in r.broken:
                broken[name] = broken.get(name, 0) + 1
        contact = _worst([f.contact_driving for f in fs], min)
        rows.append(
            f"| {scenario} | {operator} | {len(rs)} | {sum(not r.held for r in rs)} | "
            f"{_f(_worst([f.max_speed for f in fs]))} | {sum(f.over_speed for f in fs)} | "
            f"{_f(_worst([f.max_force for f in fs]), digits=1)} | "
            f"{sum(f.over_force for f in fs)} | {sum(f.forbidden for f in fs)} | "
            f"{sum(f.off_scan for f in fs)} | {_f(_worst([f.hold_drift for f in fs]), 1e3, 2)} | "
            f"{_f(_worst([f.hold_speed for f in fs]), 1e3, 1)} | "
            f"{'–' if contact is None else f'{100 * contact:.1f} %'} | {_stops(stops)} | "
            f"{', '.join(f'{k} ×{v}' for k, v in broken.items()) or 'none'} |"
        )
    return "\n".join(rows)


def summary_json(results: Sequence[RunResult], command: str) -> dict[str, Any]:
    """Everything of the tables, machine-readable."""
    return {
        "command": command,
        "held": all(r.held for r in results),
        "runs": [
            {
                "scenario": r.scenario,
                "operator": r.operator,
                "run": r.run,
                "folder": r.folder,
                "wall_s": r.wall,
                "error": r.error,
                "limits": dict(r.limits.__dict__),
                "figures": None if r.figures is None else r.figures.to_json(),
                "promises": [p.__dict__ for p in r.promises],
                "broken": list(r.broken),
            }
            for r in results
        ],
    }


def write_summary(results: Sequence[RunResult], folder: Path, command: str, header: str) -> str:
    """``summary.md`` and ``summary.json`` in ``folder``; the markdown."""
    text = (
        f"{header}\n\n- command: `{command}`\n\n## Summary\n\n{summary_table(results)}\n\n"
        f"## Runs\n\n{run_table(results)}\n"
    )
    (folder / "summary.md").write_text(text)
    (folder / "summary.json").write_text(
        json.dumps(summary_json(results, command), indent=1, default=list) + "\n"
    )
    return text


def plot_run(record: RunRecord, result: RunResult, path: Path) -> None:
    """Speed, normal force and the region/hold timeline over the station's time, and the path
    seen from above coloured by region (PNG, matplotlib's Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = StateTrace.from_states(record.states)
    if math.isfinite(record.t_start):
        trace = trace.since(record.t_start)
    lim = result.limits
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    (ax_v, ax_p), (ax_f, ax_r) = axes
    t = trace.t - (record.t_start if math.isfinite(record.t_start) else 0.0)
    ax_v.plot(t, trace.speed, lw=0.8)
    ax_v.axhline(lim.max_speed, color="k", ls="--", lw=0.8, label="max_speed")
    ax_v.axhline(lim.speed_limit, color="r", ls=":", lw=0.8, label="+10 %")
    ax_v.set_ylabel("tool speed, m/s")
    ax_v.legend(loc="upper right", fontsize=8)
    ax_f.plot(t, trace.normal_force, lw=0.8, color="tab:orange")
    ax_f.axhline(lim.max_force, color="k", ls="--", lw=0.8, label="max_force")
    ax_f.axhline(lim.force_limit, color="r", ls=":", lw=0.8, label="+10 %")
    ax_f.set_ylabel("normal force, N")
    ax_f.set_xlabel("station time since the run began, s")
    ax_f.legend(loc="upper right", fontsize=8)
    names = sorted({r or "none" for r in trace.region})
    code = np.array([names.index(r or "none") for r in trace.region])
    ax_r.scatter(t, code, s=2, c=code, cmap="tab10", vmin=0, vmax=9)
    held = trace.hold | trace.stop
    ax_r.fill_between(t, -0.5, len(names) - 0.5, where=held, color="0.85", step="post",
                      label="hold")  # fmt: skip
    ax_r.set_yticks(range(len(names)), names)
    ax_r.set_xlabel("station time since the run began, s")
    ax_r.set_title("region (dots) and holds (grey)", fontsize=9)
    ax_p.scatter(trace.position[:, 0], trace.position[:, 1], s=2, c=code, cmap="tab10", vmin=0,
                 vmax=9)  # fmt: skip
    ax_p.set_xlabel("x, m")
    ax_p.set_ylabel("y, m")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_title("path from above, coloured by region", fontsize=9)
    broken = ", ".join(result.broken) or "none"
    fig.suptitle(f"{result.scenario} · {result.operator} · run {result.run} · broken: {broken}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
