"""A stress campaign: every scenario × operator × run, one station process per run, one after
the other (the machine's cores go to the station), judged and reported as it goes."""

from __future__ import annotations

import shlex
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from teleop_vf.paths import config_path

from .promises import Limits
from .report import RunResult, evaluate, plot_run, run_table, write_summary
from .runner import RunSettings, run_one

__all__ = ["DEFAULT_SCENARIOS", "Campaign", "run_campaign"]

#: The scenarios of a campaign without ``--config``.
DEFAULT_SCENARIOS = tuple(
    str(config_path(f"bunny_{name}.yaml")) for name in ("force", "speed", "guidance")
)


@dataclass(frozen=True)
class Campaign:
    """What to run: scenario files, operator names, runs each, station seconds per run, the
    base seed and the report folder."""

    configs: tuple[str, ...]
    operators: tuple[str, ...]
    runs: int
    seconds: float
    seed: int
    report: Path
    settings: RunSettings = field(default_factory=RunSettings)

    def command(self) -> str:
        parts = ["teleop-vf", "stress"]
        for c in self.configs:
            parts += ["--config", c]
        parts += ["--operators", ",".join(self.operators), "--runs", str(self.runs)]
        parts += ["--seconds", f"{self.seconds:g}", "--seed", str(self.seed)]
        parts += ["--report", str(self.report)]
        return shlex.join(parts)


def run_campaign(
    campaign: Campaign, progress: Callable[[str], None] = lambda _line: None
) -> tuple[list[RunResult], str]:
    """Run ``campaign``; its results and the summary markdown (also in ``summary.md``).

    On KeyboardInterrupt the runs done so far are summarised before it propagates.
    """
    limits = {c: Limits.from_scenario(c) for c in campaign.configs}
    campaign.report.mkdir(parents=True, exist_ok=True)
    results: list[RunResult] = []
    header = "# teleop-vf stress"
    total = len(campaign.configs) * len(campaign.operators) * campaign.runs
    try:
        for config in campaign.configs:
            for operator in campaign.operators:
                for run in range(campaign.runs):
                    folder = campaign.report / Path(config).stem / f"{operator}-{run}"
                    progress(
                        f"[stress] {len(results) + 1}/{total}: {Path(config).stem}, {operator}, "
                        f"run {run} ({campaign.seconds:g} s)"
                    )
                    record = run_one(
                        config, operator, run, campaign.seed, campaign.seconds, limits[config],
                        folder, campaign.settings,
                    )  # fmt: skip
                    result = evaluate(record, limits[config], str(folder))
                    if record.states:
                        plot_run(record, result, folder / "plot.png")
                    results.append(result)
                    progress(run_table([result]).splitlines()[-1])
    finally:
        text = write_summary(results, campaign.report, campaign.command(), header)
    return results, text


def held(results: Sequence[RunResult]) -> bool:
    """Whether every run kept every promise."""
    return all(r.held for r in results)
