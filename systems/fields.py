"""Fixture fields from the camera's clouds, computed off the control loop.

:class:`FieldComputation` turns each new :class:`teleop_vf.field.cloud.PointCloud` into a
:class:`teleop_vf.control.fixture.FixtureField` (the force, speed, guidance, direction and
orientation fields of the scenario, each by :func:`teleop_vf.field.pipeline.compute_field`) and holds the newest one on its
``fixture_field`` output.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import logging
import multiprocessing
import os
import signal
from collections.abc import Mapping

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from teleop_vf.control.fixture import (
    BASE_ORDER,
    SCAN_EDGE,
    FixtureField,
    ForbiddenBand,
    approach_limited,
    scan_edge,
)
from teleop_vf.field.cloud import PointCloud
from teleop_vf.field.pipeline import compute_field
from teleop_vf.field.regions import CreaseSelector
from teleop_vf.field.spec import FieldSpec, RegionSpec, with_region
from teleop_vf.processes import exit_with_parent

__all__ = [
    "CREASE_REGION",
    "FIXTURE_ROLES",
    "ROLE_KINDS",
    "FieldComputation",
    "fixture_field_from_cloud",
]

log = logging.getLogger(__name__)

#: The roles a field plays in a fixture (the keyword arguments of FixtureField.from_results).
FIXTURE_ROLES = ("force", "speed", "guidance", "direction", "orientation")
#: The field kinds (a spec's ``field``) each role takes.
ROLE_KINDS = {
    "force": ("laplace", "heat"),
    "speed": ("laplace", "heat"),
    "guidance": ("guidance",),
    "direction": ("direction",),
    "orientation": ("orientation",),
}
#: The name of the region of creases the tool tip cannot follow (see fixture_field_from_cloud).
CREASE_REGION = "crease"
#: Within this distance (m) of the tool a forbidden crease moves at most a step per cloud
#: (:func:`fixture_field_from_cloud`): four of the scenarios' 2.5 mm steps and a tip radius
#: beyond, as far as a growing crease could reach toward the tool before the next cloud.
CREASE_LIMIT_RADIUS = 0.02


def fixture_field_from_cloud(
    cloud: PointCloud,
    specs: Mapping[str, FieldSpec],
    reach: float = 0.02,
    crease: CreaseSelector | None = None,
    edge_band: float = 0.0,
    band_step: float = 0.0,
    previous: tuple[tuple[str, ForbiddenBand], ...] = (),
    tool: np.ndarray | None = None,
) -> FixtureField:
    """Compute every spec of ``specs`` (role → world-frame spec) on ``cloud`` and bundle them.
    Runs in the worker process too: it must stay picklable by reference (module level).

    ``crease`` keeps the tool off the creases its tip cannot follow: with a guidance field they
    are one more obstacle region of it, :data:`CREASE_REGION` (so the flow goes around them);
    without, the same points are forbidden in the fixture
    (:meth:`FixtureField.from_results`). Either way a region of the specs keeps its points.
    ``edge_band`` (m, 0: none) makes the points within that distance of the scan's open
    boundary (``Surface.edge``, the border of what the camera saw) the forbidden region
    :data:`SCAN_EDGE`: a wall the tool slides along or stops at. ``previous`` (the last
    field's ``bands``) and ``band_step`` (m) limit how far each of these forbidden regions
    comes nearer per cloud (:func:`teleop_vf.control.fixture.approach_limited`): the scan's
    edge everywhere, a crease within :data:`CREASE_LIMIT_RADIUS` of ``tool`` (the tool's
    position when the cloud was taken up; without it, everywhere)."""
    specs = dict(specs)
    guided = "guidance" in specs
    if crease is not None and guided:
        specs["guidance"] = with_region(
            specs["guidance"], RegionSpec(CREASE_REGION, crease, role="obstacle")
        )
    results = {role: compute_field(cloud, spec, name=role) for role, spec in specs.items()}
    base = next(results[r] for r in BASE_ORDER if r in results)
    forbidden, clearance, before = {}, {}, dict(previous)
    points = base.surface.points
    if crease is not None and not guided:
        # The creases proper, widened by the selector's margin as a band: a band, not its mask,
        # keeps a point that the noise takes out of one cloud's creases for that cloud.
        core = dataclasses.replace(crease, margin=0.0).mask(base.cloud, base.surface.normals)
        forbidden[CREASE_REGION] = approach_limited(
            points,
            core,
            crease.margin,
            previous=before.get(CREASE_REGION),
            step=band_step,
            around=tool,
            radius=CREASE_LIMIT_RADIUS,
        )
        clearance[CREASE_REGION] = crease.clearance
    if edge_band > 0:
        forbidden[SCAN_EDGE] = scan_edge(
            base.surface, edge_band, previous=before.get(SCAN_EDGE), step=band_step
        )
    return FixtureField.from_results(
        reach=reach, forbidden=forbidden, forbidden_clearance=clearance, **results
    )


def _warm_up() -> None:  # starts the worker (and its imports) while the simulation initialises
    return None


#: How much nicer than the simulation the worker process runs: on a machine with few cores
#: the control loop, not the next field, must get the CPU when both want it.
WORKER_NICENESS = 10


def _init_worker() -> None:
    # Ctrl-C reaches the whole process group: the simulation's process stops the worker. A
    # parent that dies otherwise (SIGKILL) takes the worker with it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent()
    try:
        os.nice(WORKER_NICENESS)
    except OSError:  # not permitted here: run at the same priority
        pass


class _Held:
    """The state's value: a field (or None), its cloud's stamp, how many newer fields in a
    row waited and the newest of them (see :class:`FieldComputation`). Drake copies a system's
    state for every unrestricted update (pydrake deep-copies Python values): a deep copy of a FixtureField
    costs tens of milliseconds, 20 times a second. The field is immutable and the state is only
    ever replaced, so a copy may share it."""

    __slots__ = ("field", "stamp", "waited", "waiting")

    def __init__(
        self,
        field: FixtureField | None,
        stamp: int,
        waited: int = 0,
        waiting: FixtureField | None = None,
    ) -> None:
        self.field = field
        self.stamp = stamp
        self.waited = waited
        self.waiting = waiting

    def __copy__(self) -> _Held:
        return self

    def __deepcopy__(self, memo) -> _Held:
        return self


class FieldComputation(LeafSystem):
    """Input ports ``point_cloud`` (abstract PointCloud, world frame) and ``cloud_stamp`` (1: the
    capture's number, 0 before the first), ``tool_position`` (3, optional); outputs
    ``fixture_field`` (abstract :class:`FixtureField`, or None until the first field exists)
    and ``waiting_field`` (the field that waits, or None).

    A field that waits. A new field that would put the tool inside a forbidden region where the
    field in use does not waits, for as long as it would (the newest one waiting; ``waits``
    counts them), or at most ``max_waits`` clouds in a row if that is given: the fixture keeps
    the tool a margin from the border of the field it has, not of the next one, so a field
    taken with the tool inside would make a violation that no motion of the tool made.
    Meanwhile the field is on ``waiting_field``, and the fixture filter steers the tool out of
    that region and its margin with it, so that the field is taken with the tool clear. Where
    the arm cannot move the tool that way (at the edge of its reach, or while the tool waits
    for its orientation on a steep slope) the field in use stays until the tool is clear.

    ``specs`` maps fixture roles (:data:`FIXTURE_ROLES`) to world-frame field specs;
    ``crease`` (a :class:`CreaseSelector`, world metres) makes every field keep the tool off the
    creases its tip cannot follow, and ``edge_band`` (m) off the band along the scan's edge;
    each comes at most ``band_step`` (m) nearer per cloud (see
    :func:`fixture_field_from_cloud`).

    The first field. An initialisation event computes it synchronously when the cloud on the
    input already holds points. The station's camera captures in its own initialisation event,
    and Drake computes all of a diagram's initialisation updates from the same, pre-update
    state, so there the first cloud arrives only after initialisation: then the first periodic
    check (at t = 0, before the first control step is taken) computes it synchronously. Until a
    field exists the fixture filter holds the tool still.

    Later clouds. With ``asynchronous`` (the default), a new stamp is sent to a one-worker
    ``ProcessPoolExecutor`` (a separate process, so the numerics do not hold the simulation's
    GIL, and :data:`WORKER_NICENESS` below the simulation's priority; the cloud is pickled in
    and the FixtureField out), and the periodic check every
    ``check_period`` seconds only asks ``future.done()``, which never blocks: the control loop
    runs on with the previous field until the new one is ready, and the check swaps it into the
    state. While one computation runs, newer clouds wait and only the newest is computed next.
    Without ``asynchronous`` each new cloud is computed synchronously in the check (deterministic,
    but the loop stalls for the computation). Which step a field arrives at depends on wall-clock
    time; the executor lives outside the Context, so one simulation at a time may use this
    system. Call :meth:`close` at the end.
    """

    def __init__(
        self,
        specs: Mapping[str, FieldSpec],
        *,
        check_period: float = 0.05,
        asynchronous: bool = True,
        reach: float = 0.02,
        crease: CreaseSelector | None = None,
        edge_band: float = 0.0,
        band_step: float = 0.0,
        max_waits: int | None = None,
    ) -> None:
        super().__init__()
        if max_waits is not None and not max_waits >= 0:
            raise ValueError(f"max_waits must not be negative, got {max_waits}")
        if not edge_band >= 0:
            raise ValueError(f"edge_band must not be negative, got {edge_band}")
        if not band_step >= 0:
            raise ValueError(f"band_step must not be negative, got {band_step}")
        unknown = set(specs) - set(FIXTURE_ROLES)
        if unknown or not specs:
            raise ValueError(f"fixture fields need roles among {FIXTURE_ROLES}, got {list(specs)}")
        if not check_period > 0:
            raise ValueError("check_period must be positive")
        #: The newest field swapped in (an immutable value), for queries from outside the
        #: diagram such as the link's ``field`` queryable; None until the first one.
        self.latest: FixtureField | None = None
        self._specs = dict(specs)
        self._reach = float(reach)
        # What fixture_field_from_cloud takes beside the cloud.
        self._arguments = (self._specs, self._reach, crease, float(edge_band), float(band_step))
        self._executor: cf.Executor | None = None
        self._future: cf.Future | None = None
        self._pending_stamp = 0
        self._max_waits = None if max_waits is None else int(max_waits)
        self.computations = 0
        #: New fields that waited because they would have put the tool in a forbidden region.
        self.waits = 0
        if asynchronous:
            # spawn, not fork: the parent holds Drake's and numba's threads.
            self._executor = cf.ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
            )
            self._executor.submit(_warm_up)

        self._cloud = self.DeclareAbstractInputPort(
            "point_cloud", AbstractValue.Make(PointCloud(np.zeros((0, 3))))
        )
        self._stamp = self.DeclareVectorInputPort("cloud_stamp", 1)
        self._tool = self.DeclareVectorInputPort("tool_position", 3)
        self._field = self.DeclareAbstractState(AbstractValue.Make(_Held(None, 0)))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(check_period, 0.0, self._check)
        self.DeclareAbstractOutputPort(
            "fixture_field",
            lambda: AbstractValue.Make(None),
            self.CalcFixtureField,
            prerequisites_of_calc={self.abstract_state_ticket(self._field)},
        )
        self.DeclareAbstractOutputPort(
            "waiting_field",
            lambda: AbstractValue.Make(None),
            self.CalcWaitingField,
            prerequisites_of_calc={self.abstract_state_ticket(self._field)},
        )

    def _arguments_after(self, context, field: FixtureField | None) -> tuple:
        """fixture_field_from_cloud's arguments beside the cloud, after ``field`` (its bands),
        with the tool where it is now."""
        return (*self._arguments, () if field is None else field.bands, self._tool_at(context))

    def _tool_at(self, context) -> np.ndarray | None:
        """The tool's position, or None if its port is unconnected or the value not finite."""
        if not self._tool.HasValue(context):
            return None
        x = np.array(self._tool.Eval(context), dtype=float)
        return x if np.isfinite(x).all() else None

    def _compute_now(self, context, state) -> None:
        stamp = int(self._stamp.Eval(context)[0])
        held = context.get_abstract_state(self._field).get_value()
        field = fixture_field_from_cloud(
            self._cloud.Eval(context), *self._arguments_after(context, held.field)
        )
        self._take(context, state, held, field, stamp)

    def _take(self, context, state, held: _Held, new: FixtureField, stamp: int) -> FixtureField:
        """Swap ``new`` (of cloud ``stamp``) into the state, or let it wait (see the class);
        returns the field in use."""
        self.computations += 1
        if (
            held.field is not None
            and (self._max_waits is None or held.waited < self._max_waits)
            and self._lays_region_under_tool(context, held.field, new)
        ):
            self.waits += 1
            log.info("the field of cloud %d waits: it has a forbidden region under the tool", stamp)
            state.get_mutable_abstract_state(self._field).set_value(
                _Held(held.field, held.stamp, held.waited + 1, new)
            )
            return held.field
        self.latest = new
        state.get_mutable_abstract_state(self._field).set_value(_Held(new, stamp))
        return new

    def _initialize(self, context, state) -> None:
        if len(self._cloud.Eval(context).points):
            self._compute_now(context, state)

    def _check(self, context, state) -> None:
        held = context.get_abstract_state(self._field).get_value()
        field, have = held.field, held.stamp
        if field is None:
            if len(self._cloud.Eval(context).points):
                self._compute_now(context, state)
            return
        if self._future is not None and self._future.done():
            future, self._future = self._future, None
            try:
                new = future.result()
            except cf.process.BrokenProcessPool as e:
                self._fall_back_to_thread(e)
            except Exception as e:  # a bad cloud keeps the previous field
                log.warning(
                    "field of cloud %d failed, keeping the previous one: %s", self._pending_stamp, e
                )
            else:
                field = self._take(context, state, held, new, self._pending_stamp)
                have = self._pending_stamp if field is new else have
        stamp = int(self._stamp.Eval(context)[0])
        if stamp <= max(have, self._pending_stamp) or self._future is not None:
            return
        cloud = self._cloud.Eval(context)
        if self._executor is None:
            self._pending_stamp = stamp
            self._compute_now(context, state)
            return
        self._pending_stamp = stamp
        arguments = self._arguments_after(context, field)
        try:
            self._future = self._executor.submit(fixture_field_from_cloud, cloud, *arguments)
        except cf.process.BrokenProcessPool as e:
            self._fall_back_to_thread(e)
            self._future = self._executor.submit(fixture_field_from_cloud, cloud, *arguments)

    def _lays_region_under_tool(self, context, old: FixtureField, new: FixtureField) -> bool:
        """Whether ``new`` puts the tool (if its port is connected) in a forbidden region where
        ``old`` does not."""
        x = self._tool_at(context)
        return x is not None and new.forbids(x) and not old.forbids(x)

    def _fall_back_to_thread(self, error: BaseException) -> None:
        # A worker process that cannot start (e.g. a main script without the
        # ``if __name__ == "__main__"`` guard that spawn needs) or died: a thread still keeps
        # the loop running, at the cost of sharing the GIL with it.
        log.warning("field worker process unusable (%s); computing in a thread", error)
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
        self._executor = cf.ThreadPoolExecutor(max_workers=1)
        self._future = None

    def CalcFixtureField(self, context, output: AbstractValue) -> None:
        output.set_value(context.get_abstract_state(self._field).get_value().field)

    def CalcWaitingField(self, context, output: AbstractValue) -> None:
        output.set_value(context.get_abstract_state(self._field).get_value().waiting)

    def close(self) -> None:
        """Stop the worker process (a running computation is abandoned)."""
        if self._executor is not None:
            if self._future is not None:
                self._future.cancel()
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
            self._future = None
