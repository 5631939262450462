"""Whole-process benchmark (``teleop-vf bench --whole-process``): the ``field`` command as a user
runs it against the authors' reference stack as a script, each a new process timed from its
start to its exit.

For each size the bunny is resampled once (``bunny_cloud(n, seed)``, as ``teleop-vf bench``
does) and written with a Laplace spec of bench's two sphere regions into a temporary folder.
Each round runs both commands on them, one after the other, alternating which goes first:

- ours: ``teleop-vf field CLOUD.npz --spec SPEC.yaml --out OUT.npz``;
- reference: ``python -m teleop_vf.experiments.reference_field CLOUD.npz SPEC.yaml OUT.npz``.

The first round is reported on its own (the first start of the interpreter, the libraries and
the kernels' caches since the files were last read) and left out of the medians. The kernels
must have been compiled (``./run setup``): otherwise the benchmark refuses to run, as the
first ``field`` would time numba's compiler.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleop_vf.errors import TeleopVFError
from teleop_vf.experiments.bench import VALUES, Machine, bench_regions, load_average, machine
from teleop_vf.experiments.data import bunny_cloud
from teleop_vf.experiments.reference import ReferenceUnavailable

__all__ = ["KernelsNotCompiled", "WholeProcessReport", "WholeProcessRun", "run_whole_process"]

Progress = Callable[[str], None] | None

_COMPUTED = re.compile(r"computed in ([0-9.]+) s")


class KernelsNotCompiled(TeleopVFError, RuntimeError):
    """The numba kernels are not compiled yet: a whole-process time would be the compiler's."""


@dataclass(frozen=True)
class WholeProcessRun:
    """One round at one size: wall seconds of each process, and the compute time each printed."""

    points: int
    round: int
    ours_s: float
    reference_s: float
    ours_compute_s: float
    reference_compute_s: float
    ours_first: bool  # whether ours ran first in this round

    @property
    def ratio(self) -> float:
        """Reference time / our time."""
        return self.reference_s / self.ours_s


@dataclass(frozen=True)
class WholeProcessReport:
    """Rounds per size (round 0: the first run), the settings and the machine."""

    runs: tuple[WholeProcessRun, ...]
    rounds: int
    seed: int
    machine: Machine
    command: str
    ours_command: str
    reference_command: str

    def to_markdown(self) -> str:
        """The report as Markdown: machine, commands, one row per round, the medians."""
        m = self.machine
        lines = [
            "## Whole process: `teleop-vf field` against the reference stack as a script",
            "",
            f"- command: `{self.command}`",
            f"- machine: {m.cores} cores, {m.cpu}; {m.system}",
            f"- Python {m.python}, numpy {m.numpy}, scipy {m.scipy}; our factorization: {m.solver}",
            f"- load average (1 min) before / after: {m.load[0]:.2f} / {m.load[1]:.2f}",
            f"- ours: `{self.ours_command}`",
            f"- reference: `{self.reference_command}`",
            "- each time is a process from its start to its exit (`subprocess.run`); "
            "`computed` is what the process printed for its own computation (reading, "
            "imports and writing excluded); rounds alternate which process goes first; "
            "round 0 is the first run after the inputs were written and is not in the medians",
            "",
            "| points | round | ours (s) | ours computed (s) | reference (s) "
            "| reference computed (s) | ratio |",
            "|---:|---|---:|---:|---:|---:|---:|",
        ]
        for n in dict.fromkeys(r.points for r in self.runs):
            runs = [r for r in self.runs if r.points == n]
            for r in runs:
                label = "0 (first run)" if r.round == 0 else str(r.round)
                lines.append(
                    f"| {n:,} | {label} | {r.ours_s:.2f} | {r.ours_compute_s:.2f} "
                    f"| {r.reference_s:.2f} | {r.reference_compute_s:.2f} | {r.ratio:.1f}× |"
                )
            timed = [r for r in runs if r.round > 0]
            if timed:
                ours = statistics.median(r.ours_s for r in timed)
                ref = statistics.median(r.reference_s for r in timed)
                lines.append(
                    f"| {n:,} | **median of {len(timed)}** | **{ours:.2f}** "
                    f"| {statistics.median(r.ours_compute_s for r in timed):.2f} "
                    f"| **{ref:.2f}** "
                    f"| {statistics.median(r.reference_compute_s for r in timed):.2f} "
                    f"| **{ref / ours:.1f}×** |"
                )
        return "\n".join(lines)


def _ours_command() -> list[str]:
    """``teleop-vf`` beside this interpreter (the console script a user runs), else
    ``python -m teleop_vf``."""
    script = Path(sys.executable).with_name("teleop-vf")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "teleop_vf"]


def _timed(command: list[str], cwd: Path) -> tuple[float, float]:
    """Wall seconds of ``command`` from start to exit and the compute seconds it printed."""
    start = time.perf_counter()
    # (In ``cwd``, the inputs' folder: ``python -m`` puts its working directory first on the
    # path, where a checkout's own ``teleop_vf`` folder would shadow the installed package.)
    done = subprocess.run(command, capture_output=True, text=True, check=False, cwd=cwd)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"{' '.join(command)} exited {done.returncode}: {tail}")
    found = _COMPUTED.search(done.stdout)
    return wall, float(found.group(1)) if found else float("nan")


def _write_inputs(folder: Path, n: int, seed: int) -> tuple[Path, Path]:
    """The bunny resampled to ``n`` points (NPZ) and a Laplace spec of bench's regions."""
    cloud = folder / f"bunny{n}.npz"
    np.savez(cloud, points=np.asarray(bunny_cloud(n, seed=seed).points))
    lines = ["field: laplace", "regions:"]
    for (name, sphere), value in zip(bench_regions(), VALUES):
        center = ", ".join(repr(float(c)) for c in sphere.center)
        lines.append(
            f"  - {{name: {name}, select: {{sphere: {{center: [{center}], "
            f"radius: {float(sphere.radius)!r}}}}}, value: {value!r}}}"
        )
    spec = folder / "spec.yaml"
    spec.write_text("\n".join(lines) + "\n")
    return cloud, spec


def run_whole_process(
    sizes: Sequence[int] = (100_000,),
    rounds: int = 3,
    seed: int = 0,
    *,
    progress: Progress = None,
    command: str | None = None,
) -> WholeProcessReport:
    """Time both processes ``rounds`` times per size after a first round reported apart.

    Raises :class:`KernelsNotCompiled` when numba's cache lacks kernels (``./run setup``
    compiles them) and :class:`teleop_vf.experiments.reference.ReferenceUnavailable` when the
    reference stack is not installed.
    """
    from teleop_vf.warmup import uncompiled

    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    missing = uncompiled()
    if missing:
        raise KernelsNotCompiled(
            f"{len(missing)} numba kernels are not compiled yet (e.g. {missing[0]}): run "
            "./run setup (or python -m teleop_vf.warmup) first"
        )
    for name in ("open3d", "robust_laplacian", "pcdiff"):
        if importlib.util.find_spec(name) is None:
            raise ReferenceUnavailable(
                f"the reference stack needs '{name}': install the 'reference' extra "
                "(pip install -e '.[reference]', or ./run setup)"
            )
    load_before = load_average()
    ours = _ours_command()
    reference = [sys.executable, "-m", "teleop_vf.experiments.reference_field"]
    runs = []
    folder = Path(tempfile.mkdtemp(prefix="teleop_vf_whole_"))
    try:
        for n in sizes:
            cloud, spec = _write_inputs(folder, int(n), seed)
            mine = [*ours, "field", str(cloud), "--spec", str(spec), "--out", str(folder / "a.npz")]
            theirs = [*reference, str(cloud), str(spec), str(folder / "b.npz")]
            for r in range(rounds + 1):
                first = r % 2 == 0
                if first:
                    a, b = _timed(mine, folder), _timed(theirs, folder)
                else:
                    b, a = _timed(theirs, folder), _timed(mine, folder)
                runs.append(WholeProcessRun(int(n), r, a[0], b[0], a[1], b[1], first))
                if progress is not None:
                    progress(
                        f"n={int(n):,} round {r}{' (first run)' if r == 0 else ''}: ours "
                        f"{a[0]:.2f} s, reference {b[0]:.2f} s ({b[0] / a[0]:.1f}×)"
                    )
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    sizes_text = " ".join(str(int(n)) for n in sizes)
    return WholeProcessReport(
        runs=tuple(runs),
        rounds=rounds,
        seed=seed,
        machine=machine(load_before),
        command=command
        or f"teleop-vf bench --whole-process --sizes {sizes_text} --repeats {rounds}",
        ours_command="teleop-vf field CLOUD.npz --spec SPEC.yaml --out OUT.npz",
        reference_command="python -m teleop_vf.experiments.reference_field CLOUD.npz SPEC.yaml "
        "OUT.npz",
    )
