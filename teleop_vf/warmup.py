"""Compile every numba kernel of the package before its first use.

``./run setup`` runs ``python -m teleop_vf.warmup``. It drives the real code paths on clouds of
a few hundred points — every field kind (laplace, heat, guidance, distance) and selector (label,
colour in both spaces, sphere, box, indices, crease) through
:func:`~teleop_vf.field.pipeline.compute_field`, with and without a viewpoint and cleaning; a
:class:`~teleop_vf.control.fixture.FixtureField` with an obstacle and with forbidden creases,
sampled inside, near and far from the obstacle and filtering commands under each kind of hold,
and one with a stroke and a tool axis; :class:`~teleop_vf.field.query.FieldQuery`; the
admittance law, the serial chain and τ → f — so that numba compiles each kernel with the argument types the commands pass and saves it in its
cache (``__pycache__`` beside each module), or loads it from there when the cache is fresh. Each
kernel compiled prints one line (numba's event API), so a long compile is not a silent one.

numba checks a cached kernel against the source of its own module only (a hash of its content),
not against the modules of the kernels it calls or inlines. The warm-up keeps, beside the
caches (``teleop_vf/__pycache__/kernels.tsv``), a digest of the sources each kernel is built
from and drops the cache of a kernel whose digest changed, so that an edit of a helper in one
module recompiles its callers in another.

:func:`kernels` lists the compiled functions of the package and :func:`unreached` those a run
of the warm-up did not reach (``tests/test_warmup.py`` fails on a kernel the warm-up misses).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import inspect
import os
import pickle
import pkgutil
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from numba.core import event
from numba.core.dispatcher import Dispatcher

import teleop_vf

__all__ = [
    "KERNEL_PACKAGES",
    "kernels",
    "main",
    "run_code_paths",
    "uncompiled",
    "unreached",
    "warm_up",
]

#: Kernels that serve more than one argument type on purpose, with how many: the assembly of
#: the diffusion systems is real for scalar fields and complex for direction fields.
SIGNATURES: dict[str, int] = {"field.diffusion._assemble": 2}

#: The packages that hold the compiled kernels (the pure layers that import numba).
KERNEL_PACKAGES = ("teleop_vf.field", "teleop_vf.control")
#: Where the warm-up keeps its record: kernel, cache index, digest of its sources.
RECORD = Path(teleop_vf.__file__).parent / "__pycache__" / "kernels.tsv"

Log = Callable[[str], None]
#: Kernels to compile from which the warm-up starts a second compiling process.
HELPER_THRESHOLD = 8


# ----------------------------------------------------------------------------------------------
# The kernels


def import_modules(packages: Iterable[str] = KERNEL_PACKAGES) -> list[types.ModuleType]:
    """Import every module of ``packages`` (and the packages themselves)."""
    modules = []
    for name in packages:
        package = importlib.import_module(name)
        modules.append(package)
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{name}."):
            if not info.name.endswith(".__main__"):  # (running it would start the CLI)
                modules.append(importlib.import_module(info.name))
    return modules


def kernels(modules: Iterable[types.ModuleType] | None = None) -> dict[str, Dispatcher]:
    """The compiled functions (numba dispatchers) defined in ``modules`` (default: every
    ``teleop_vf`` module imported so far), by ``module.function`` without the package prefix."""
    if modules is None:
        modules = [m for n, m in list(sys.modules.items()) if n.startswith("teleop_vf.")]
    found: dict[str, Dispatcher] = {}
    for module in modules:
        for value in vars(module).values():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == module.__name__:
                found[_name(value)] = value
    return dict(sorted(found.items()))


def _name(kernel: Dispatcher) -> str:
    module = kernel.py_func.__module__.removeprefix("teleop_vf.")
    return f"{module}.{kernel.py_func.__qualname__}"


def _inlined(kernel: Dispatcher) -> bool:
    """Inlined into its callers (``inline="always"``): never compiled or cached on its own."""
    return kernel.targetoptions.get("inline") == "always"


def _code_names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def callees(kernel: Dispatcher) -> set[Dispatcher]:
    """The kernels ``kernel`` calls or inlines, directly or through others."""
    found: set[Dispatcher] = set()
    todo = [kernel]
    while todo:
        k = todo.pop()
        scope = k.py_func.__globals__
        for name in _code_names(k.py_func.__code__):
            value = scope.get(name)
            if isinstance(value, Dispatcher) and value is not kernel and value not in found:
                found.add(value)
                todo.append(value)
    return found


def unreached(candidates: dict[str, Dispatcher]) -> list[str]:
    """The kernels of ``candidates`` that nothing compiled or loaded in this process: neither
    they nor a kernel that calls them has a signature (a kernel loaded from the cache brings
    its callees' code with it, without giving them signatures)."""
    reached: set[Dispatcher] = set()
    for kernel in candidates.values():
        if kernel.signatures:
            reached |= {kernel, *callees(kernel)}
    return [name for name, kernel in candidates.items() if kernel not in reached]


# ----------------------------------------------------------------------------------------------
# Caches and the record of their sources


def _index_path(kernel: Dispatcher) -> Path:
    return Path(kernel._cache._cache_file._index_path)


def _cached(kernel: Dispatcher) -> bool:
    """Whether numba's cache holds a fresh entry of ``kernel`` for this machine."""
    magic = kernel.targetctx.codegen().magic_tuple()
    return any(key[1] == magic for key in kernel._cache._cache_file._load_index())


def uncompiled() -> list[str]:
    """The kernels of the package that numba's cache does not hold for this machine yet (their
    first call would compile them): what ``./run setup`` leaves empty."""
    found = kernels(import_modules())
    return [name for name, k in found.items() if not _inlined(k) and not _cached(k)]


def _sources_digest(kernel: Dispatcher) -> str:
    """A digest of the source files of ``kernel`` and of every kernel it calls or inlines."""
    files = sorted({inspect.getsourcefile(k.py_func) for k in (kernel, *callees(kernel))})
    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def _read_record(path: Path) -> dict[str, str]:
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return {}
    return dict(line.split("\t")[1:3] for line in lines if line.count("\t") == 2)


def _write_record(path: Path, found: dict[str, Dispatcher]) -> None:
    lines = [
        f"{name}\t{_index_path(k)}\t{_sources_digest(k)}"
        for name, k in found.items()
        if not _inlined(k)
    ]
    try:
        path.parent.mkdir(exist_ok=True)
        path.write_text("".join(f"{line}\n" for line in lines))
    except OSError:  # a read-only checkout: numba caches elsewhere, nothing to record here
        pass


def drop_stale(found: dict[str, Dispatcher], record: dict[str, str]) -> list[str]:
    """Delete the caches of the kernels whose sources (their callees' included) changed since
    the record was written; returns their names."""
    dropped = []
    for name, kernel in found.items():
        if _inlined(kernel):
            continue
        index = _index_path(kernel)
        old = record.get(str(index))
        if old is None or old == _sources_digest(kernel) or not index.exists():
            continue
        for stale in (index, *index.parent.glob(f"{index.stem}.*.nbc")):
            stale.unlink(missing_ok=True)
        dropped.append(name)
    return dropped


def _recompile_callers_of_uncached(found: dict[str, Dispatcher]) -> list[str]:
    """Compile afresh the kernels this process loaded that call a kernel numba's cache lacks:
    a kernel only ever called from other kernels compiles (and is cached) with its callers, so
    its cache, once gone, would not come back while theirs loads. Returns their names."""
    missing = {k for k in found.values() if not _inlined(k) and not _cached(k)}
    if not missing:
        return []
    again = [
        name
        for name, k in found.items()
        if k not in missing and k.signatures and callees(k) & missing
    ]
    for name in again:
        found[name].recompile()
    return again


# ----------------------------------------------------------------------------------------------
# Progress


class _Progress(event.Listener):
    """One line per kernel compiled: ``compiling kernels 12/35: field.laplacian._cell (4.1 s)``,
    its own time (kernels it compiles on the way are timed on their own lines)."""

    def __init__(self, expected: int | None, log: Log, tag: str = "") -> None:
        self.expected = expected  # None: not counted (two processes compile at once)
        self.tag = tag
        self.log = log
        self.done: list[tuple[str, float]] = []
        self._stack: list[list[float]] = []  # [start, time spent in nested compiles]

    @staticmethod
    def _ours(ev: event.Event) -> bool:
        # numba compiles some of its own helpers (np.linalg's, say) as dispatchers too: their
        # time counts as the kernel's that needs them.
        return ev.data["dispatcher"].py_func.__module__.startswith("teleop_vf")

    def on_start(self, ev: event.Event) -> None:
        if self._ours(ev):
            self._stack.append([time.perf_counter(), 0.0])

    def on_end(self, ev: event.Event) -> None:
        if not self._ours(ev):
            return
        start, nested = self._stack.pop()
        took = time.perf_counter() - start
        if self._stack:
            self._stack[-1][1] += took
        own = took - nested
        self.done.append((_name(ev.data["dispatcher"]), own))
        name = self.done[-1][0]
        if self.expected is None:
            self.log(f"compiling kernels{self.tag}: {name} ({own:.1f} s)")
        else:
            total = max(self.expected, len(self.done))
            self.log(f"compiling kernels {len(self.done)}/{total}: {name} ({own:.1f} s)")


# ----------------------------------------------------------------------------------------------
# The code paths


def _sphere(n: int, seed: int, radius: float = 0.05) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * p / np.linalg.norm(p, axis=1, keepdims=True)


def _clouds():
    """A closed sphere with labels and colours (no viewpoint: normals by propagation) and a
    camera's noisy view of a bumpy cap (a viewpoint, an open edge, duplicates and an outlier)."""
    from teleop_vf.field.cloud import PointCloud

    p = _sphere(1200, 0)
    labels = np.where(p[:, 2] > 0.035, 1, 0)
    colors = np.full((len(p), 3), 200, np.uint8)
    colors[p[:, 2] < -0.035] = (200, 30, 30)
    sphere = PointCloud(p, colors=colors, labels=labels)

    rng = np.random.default_rng(1)
    q = _sphere(3000, 2)
    q = q[q[:, 2] > 0.01]
    q *= 1.0 + 0.15 * np.sin(60.0 * q[:, :1]) * np.sin(60.0 * q[:, 1:2])  # folds: creases
    viewpoint = np.array([0.0, 0.0, 0.4])
    ray = q - viewpoint
    q += rng.normal(scale=2e-4, size=(len(q), 1)) * ray / np.linalg.norm(ray, axis=1)[:, None]
    q = np.vstack([q, q[:5], [[0.0, 0.0, 0.3]]])
    tint = np.where(q[:, :1] > 0.03, [[220, 40, 40]], [[150, 150, 150]]).astype(np.uint8)
    view = PointCloud(q, colors=tint, viewpoint=viewpoint)
    return sphere, view


def _fields(sphere, view) -> dict:
    """Every field kind and selector, as a station and ``teleop-vf field`` compute them."""
    from teleop_vf.field.pipeline import compute_field
    from teleop_vf.field.regions import CreaseSelector
    from teleop_vf.field.spec import RegionSpec, parse_spec, with_region

    top = {"sphere": {"center": [0.0, 0.0, 0.05], "radius": 0.02}}
    side = {"box": {"min": [0.02, -0.06, 0.0], "max": [0.06, 0.06, 0.06]}}
    cleaning = {"voxel_size": 0.0005, "outlier_neighbors": 8}
    bottom = np.flatnonzero(sphere.points[:, 2] < -0.04)[:3].tolist()
    specs = {
        "sphere laplace": (
            sphere,
            {
                "field": "laplace",
                "regions": [
                    {"name": "soft", "select": {"label": 1}, "value": 5.0},
                    {"name": "firm", "select": {"color": [200, 30, 30], "tol": 40}, "value": 20.0},
                ],
            },
        ),
        "sphere heat": (
            sphere,
            {
                "field": "heat",
                "regions": [
                    {"name": "a", "select": top, "value": 1.0},
                    {"name": "b", "select": {"indices": bottom}, "value": 2.0},
                ],
            },
        ),
        "view force": (
            view,
            {
                "field": "laplace",
                "cleaning": cleaning,
                "regions": [
                    {"name": "soft", "select": top, "value": 5.0},
                    {
                        "name": "firm",
                        "select": {"color": [255, 50, 50], "space": "chroma", "tol": 0.2},
                        "value": 20.0,
                    },
                ],
            },
        ),
        "view speed": (
            view,
            {"field": "heat", "regions": [{"name": "slow", "select": side, "value": 0.01}]},
        ),
        "view distance": (view, {"field": "distance", "regions": [{"name": "s", "select": top}]}),
        "sphere direction": (
            sphere,
            {
                "field": "direction",
                "regions": [
                    {"name": "a", "select": top, "direction": [1.0, 0.0, 0.0]},
                    {"name": "b", "select": {"indices": bottom}, "direction": [0.0, 1.0, 0.0]},
                ],
            },
        ),
        "sphere steady direction": (
            sphere,
            {
                "field": "direction",
                "diffusion": "laplace",
                "regions": [{"name": "a", "select": top, "direction": [1.0, 0.0, 0.0]}],
            },
        ),
        "sphere orientation": (
            sphere,
            {
                "field": "orientation",
                "regions": [
                    {"name": "upright", "select": top, "tilt_deg": 0.0},
                    {
                        "name": "tilted",
                        "select": {"indices": bottom},
                        "tilt_deg": 20.0,
                        "direction": [0.0, 1.0, 0.0],
                    },
                ],
            },
        ),
    }
    results = {name: compute_field(c, parse_spec(s), name=name) for name, (c, s) in specs.items()}
    guidance = parse_spec(
        {
            "field": "guidance",
            "regions": [
                {"name": "obstacle", "select": top, "role": "obstacle"},
                {"name": "target", "select": side, "role": "target"},
            ],
        }
    )
    crease = CreaseSelector(0.004, 0.0005, 0.001, 0.001)
    guidance = with_region(guidance, RegionSpec("crease", crease, role="obstacle"))
    results["view guidance"] = compute_field(view, guidance, name="view guidance")
    results["crease"] = crease
    return results


def _fixture(results: dict) -> None:
    """A fixture with guidance (an obstacle) and one with forbidden creases, sampled and
    filtering commands under each config, as the station's fixture filter does, and checked
    as the safety monitor does."""
    from teleop_vf.control.fixture import FixtureConfig, FixtureField, filter_command
    from teleop_vf.control.fixture_step import FixtureStep, StepLayout
    from teleop_vf.control.monitor_step import MonitorStep
    from teleop_vf.control.safety import LATCH_SIZE, SafetyCheck, SafetyConfig
    from teleop_vf.control.tool_axis import lean_axis, step_tool_axis

    force, speed, guidance = results["view force"], results["view speed"], results["view guidance"]
    crease = results["crease"]
    fields = [
        # As the station's loop gets it: pickled in the field worker, unpickled in the loop.
        pickle.loads(pickle.dumps(FixtureField.from_results(force=force, guidance=guidance))),
        FixtureField.from_results(force=force, speed=speed, guidance=guidance),
        FixtureField.from_results(
            force=force,
            forbidden={
                "crease": crease.mask(force.cloud, force.surface.normals) | (force.value > 19.0),
                "scan_edge": force.surface.edge.mask,
            },
            forbidden_clearance={"crease": crease.clearance},
        ),
    ]
    configs = [FixtureConfig(), FixtureConfig(on_hold="retreat", speed_regulation=False)]
    step, layout = FixtureStep(0.1, 0.01), StepLayout()
    points = guidance.surface.points
    obstacle = np.flatnonzero(guidance.guidance.obstacle)
    at = [points[obstacle[0]], points[0] + 1e-3, points[len(points) // 2], [0.0, 0.0, 0.2]]
    for field in fields:
        for x in at:
            sample = field.sample(np.asarray(x, dtype=np.float64))
            for config in configs:
                for enabled in (True, False):
                    filter_command(np.array([0.02, 0.0, -0.01]), sample, config, enabled=enabled)
                filter_command(np.array([np.nan, 0, 0]), sample, config, last_force=5.0, lift=0.01)
                filter_command([0.01, 0.01, 0.0], sample, config, assist=1.0)
                _run_fixture_step(step, layout, field, config, x)
    # The safety monitor's check on each field, as its LeafSystem runs it: the latch a
    # read-only slice of its state, the measurements writeable arrays.
    n = 7
    monitor = MonitorStep(
        SafetyCheck(SafetyConfig(), np.full(n, -2.9), np.full(n, 2.9), np.full(n, 1.5))
    )
    latch = np.zeros(LATCH_SIZE + 1)
    latch.setflags(write=False)
    arm, out, zero = np.zeros(2 * n), np.empty(LATCH_SIZE + 1), np.zeros(3)
    for field in fields:
        for x in at:
            position = np.array(x, dtype=np.float64)
            monitor.step(
                latch[:LATCH_SIZE], field, position, zero, zero, arm[:n], arm[n:], True, False,
                out[:LATCH_SIZE],
            )  # fmt: skip
    # A stroke and a tool axis: direction and orientation fields, as the fixture filter runs
    # them (the axis turned toward the field's, rate-limited).
    direction = results["sphere direction"]
    stroked = FixtureField.from_results(
        direction=direction, orientation=results["sphere orientation"]
    )
    axis, normal = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    for x in direction.surface.points[:2]:
        sample = stroked.sample(np.asarray(x, dtype=np.float64))
        filter_command(np.array([0.02, 0.01, 0.0]), sample, configs[0], assist=1.0)
        _run_fixture_step(step, layout, stroked, configs[0], x)
        n = np.array(sample.normal)
        axis = step_tool_axis(axis, normal, n, 0.3, sample.tilt_direction, 0.01, 0.7)
        lean_axis(n, 0.3, sample.tilt_direction, 0.7)
        normal = n
    query = guidance.field_query
    query.at(points[3])
    query.at(np.array([1.0, 1.0, 1.0]))  # far from the cloud: the kd-tree's answer
    query.many(points[:10])


def _run_fixture_step(step, layout, field, config, x) -> None:
    """The fixture filter's compiled step at x, as the station's filter fills its inputs."""
    step.inputs[:] = 0.0
    step.inputs[layout.x] = x
    step.inputs[layout.command] = (0.02, 0.0, -0.01)
    step.inputs[layout.normal] = (0.0, 0.0, 1.0)
    step.inputs[layout.axis] = (0.0, 0.0, -1.0)
    step.inputs[layout.tool_axis] = (0.0, 0.0, -1.0)
    step.step(field, config)


def _control() -> None:
    """The admittance law, the serial chain and τ → f, as the station's controller runs them
    (step by step and in one call, :class:`ControlStep`), and the safety monitor's check."""
    from teleop_vf.control.admittance import AdmittanceGains, HybridForceMotionLaw
    from teleop_vf.control.control_step import MEASURED, ControlStep
    from teleop_vf.control.kinematics import SerialChain, tool_force_from_joint_torques
    from teleop_vf.control.safety import LATCH_SIZE, SafetyCheck, SafetyConfig

    n = 7
    fixed = np.tile(np.eye(4), (n, 1, 1))
    fixed[:, 2, 3] = 0.2
    axes = np.zeros((n, 3))
    axes[::2, 2] = 1.0
    axes[1::2, 1] = 1.0
    tip = np.eye(4)
    tip[2, 3] = 0.1
    chain = SerialChain(fixed=fixed, axes=axes, q_index=np.arange(n), tip=tip)
    q = np.array([0.1, 0.5, 0.2, -1.2, 0.3, 1.0, 0.4])  # away from singular poses
    J = np.empty((6, n))
    p, z, _ = chain.kinematics(q, J)
    chain.kinematics(q)
    force = tool_force_from_joint_torques(J, np.linspace(0.1, 0.7, n))
    law = HybridForceMotionLaw(
        AdmittanceGains(), np.full(n, -2.9), np.full(n, 2.9), np.full(n, 1.5), 0.001, posture=q
    )
    x = law.initial_state(q, p, z, np.zeros(n))
    for setpoint in (10.0, -1.0):
        out = np.empty_like(x)
        law.step(x, np.array([0.01, 0.0, 0.0]), setpoint, -z, force, p, z, J, np.zeros(n), out)
        x = out
    # The station's controller: the same, in one call from the measured state and torques.
    step = ControlStep(law, chain)
    state, torques = np.concatenate([q, np.full(n, 0.01)]), np.linspace(0.1, 0.7, n)
    measured = np.empty(MEASURED.size)
    step.measure(x, state, torques, measured)
    for setpoint, hold in ((10.0, False), (-1.0, False), (10.0, True)):
        out = np.empty_like(x)
        command = np.array([0.01, 0.0, 0.0])
        step.step(x, state, torques, command, setpoint, -z, hold, out, measured)
        x = out
    tilted = np.array([0.0, 0.5, -0.866]) - 0.5 * z  # a tool axis to track, off −n
    out = np.empty_like(x)
    step.step(x, state, torques, command, 10.0, -z, False, out, measured, tilted)
    law.step(x, command, 10.0, -z, force, p, z, J, np.zeros(n), out, axis_command=tilted)
    # The safety monitor's check, as its LeafSystem runs it (into a slice of its state).
    check = SafetyCheck(SafetyConfig(), np.full(n, -2.9), np.full(n, 2.9), np.full(n, 1.5))
    state = np.zeros(LATCH_SIZE + 1)
    for enable in (True, False):
        check.step(
            state[:LATCH_SIZE], np.zeros(3), force, q, np.zeros(n),
            in_forbidden=False, off_scan=False, enable=enable, out=state[:LATCH_SIZE],
        )  # fmt: skip
    check.violation(np.zeros(3), force, q, np.zeros(n))


def run_code_paths() -> None:
    """Run every code path that calls a kernel, on tiny inputs."""
    _fixture(_fields(*_clouds()))
    _control()


def _helper_paths() -> None:
    """What a second process compiles while the first runs :func:`run_code_paths`: the
    surface operators on a kd-tree's neighbours (not the grid search the pipeline starts with),
    in the order the pipeline needs them after its kNN and normals, then the control law. The
    types are the pipeline's, so the first process loads what this one has compiled."""
    from scipy.spatial import cKDTree

    from teleop_vf.field.boundary import open_boundary
    from teleop_vf.field.gradient import tangent_gradient
    from teleop_vf.field.laplacian import laplace_beltrami
    from teleop_vf.field.neighbors import knn_of
    from teleop_vf.field.surface import GRADIENT_NEIGHBORS, NEIGHBORS, OPERATOR_NEIGHBORS
    from teleop_vf.field.tangent import tangent_frames

    points = _sphere(600, 3)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    tree = cKDTree(points)
    nb = knn_of(tree, points, np.arange(len(points)), NEIGHBORS)
    frames = tangent_frames(normals)
    laplace_beltrami(points, normals, nb, tree=tree, first=OPERATOR_NEIGHBORS, frames=frames)
    open_boundary(points, normals, nb, tree=tree, frames=frames)
    tangent_gradient(points, normals, nb, k=GRADIENT_NEIGHBORS, frames=frames)
    _control()


# ----------------------------------------------------------------------------------------------
# The command


def warm_up(*, record: Path | None = RECORD, log: Log = print, prefix: str = "") -> list[str]:
    """Compile (or load) every kernel; returns the names of the kernels this process compiled
    (a second one, started when many are missing, reports its own with ``prefix``). Raises
    RuntimeError if a kernel of the package was not reached."""
    found = kernels(import_modules())
    previous = _read_record(record) if record is not None else {}
    dropped = drop_stale(found, previous)
    if dropped:
        log(f"sources changed under {len(dropped)} cached kernels: {', '.join(dropped)}")
    expected = sum(1 for k in found.values() if not _inlined(k) and not _cached(k))
    if expected:
        log(f"compiling {expected} of the package's {len(found)} kernels (numba, once)")
    start = time.perf_counter()
    # Compiling is single-threaded: a second process compiles the operators and the control law
    # meanwhile (a head start; this process still runs every path itself).
    helper = None
    if expected >= HELPER_THRESHOLD and (os.cpu_count() or 1) > 1:
        helper = subprocess.Popen(
            [sys.executable, "-m", "teleop_vf.warmup", "--helper", "--log-prefix", prefix],
            stdout=subprocess.PIPE,
            text=True,
        )
    progress = _Progress(None if helper else expected, log)
    helped = 0
    try:
        with event.install_listener("numba:compile", progress):
            run_code_paths()
            _recompile_callers_of_uncached(found)
    finally:
        if helper is not None:
            out, _ = helper.communicate()
            if helper.returncode == 0 and out.strip().isdigit():
                helped = int(out)
            else:
                log("the second compiling process failed (this one compiled what it needed)")
    missed = unreached(found)
    if missed:
        raise RuntimeError(f"the warm-up does not reach {', '.join(missed)}")
    if record is not None:
        _write_record(record, found)
    took = time.perf_counter() - start
    compiled = [name for name, _ in progress.done]
    if helped:
        log(
            f"compiled {len(compiled) + helped} kernels in {took:.1f} s ({helped} of them in a second process)"
        )
    elif compiled:
        log(f"compiled {len(compiled)} kernels in {took:.1f} s")
    else:
        log(f"all {len(found)} kernels were compiled already ({took:.1f} s to load them)")
    return compiled


def main(argv: list[str] | None = None) -> int:
    """``python -m teleop_vf.warmup [--record FILE] [--log-prefix TEXT]``."""
    parser = argparse.ArgumentParser(
        prog="python -m teleop_vf.warmup",
        description="Compile every numba kernel of teleop_vf before its first use.",
    )
    parser.add_argument(
        "--record", type=Path, default=RECORD, help=f"the kernels' record (default {RECORD})"
    )
    parser.add_argument("--log-prefix", default="", help="text put before each line on stderr")
    parser.add_argument("--helper", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    def log(line: str) -> None:
        print(f"{args.log_prefix}{line}", file=sys.stderr, flush=True)

    if args.helper:  # the second process of warm_up
        progress = _Progress(None, log, " (second process)")
        with event.install_listener("numba:compile", progress):
            _helper_paths()
        print(len(progress.done))  # for the first process's summary
        return 0
    try:
        warm_up(record=args.record, log=log, prefix=args.log_prefix)
    except RuntimeError as e:
        log(f"error: {e}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
