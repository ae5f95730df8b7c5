"""The Monte Carlo campaign of paper section 6: a grid of independent closed-loop runs.

A campaign runs :func:`sim_bridge.closed_loop.run_scenario` for every planner, behaviour set,
scenario index and information level. The four levels (and every planner) of one scenario
share its map, target trajectory, initial UAV states and detection noise: common random
numbers, so a difference between levels is the information's and not the dice's.

Seeds. Run (behaviour b, scenario i) of a campaign with seed S is seeded with
``SeedSequence([S, b, i])``, b being the behaviour's index in :data:`BEHAVIOURS` (not in the
user's selection), so one run reproduces on its own whatever else the campaign holds.

Maps. By default every scenario (b, i) drives on its own Manhattan city, generated from the
sixth child of its seed sequence (``run_scenario`` spawns the first five, for the target, the
UAVs, the noise, the planner and the behavioural record): the 100 scenarios of Table 2 then
vary the building layout and the one-way streets as well as the target. ``maps="shared"`` or a
user-supplied map runs every scenario on one city instead.

Execution. In-process (one worker), a process pool, or a Dask cluster; outcomes are keyed by
their place in the grid, so they do not depend on where or in which order runs execute.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import socket
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from gcs.target_dynamics import check_target_models
from gcs.visibility_cache import VisibilityCache
from planner.citymap import CityMap
from planner.config import INFORMATION_LEVELS, PLANNERS, PlannerConfig
from planner.errors import ConfigError
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.prediction import Predictor, ProbabilityMap
from planner.seeds import ScenarioStreams
from planner.visibility import VisibilityModel

from .closed_loop import ScenarioSpec, TargetTruth, run_scenario, simulate_target
from .target import BEHAVIOURS
from .vehicle import VehicleParams

__all__ = [
    "MAP_MODES",
    "Campaign",
    "CampaignInterrupted",
    "CampaignResult",
    "CampaignSettings",
    "ProgressFn",
    "RunOutcome",
    "RunTask",
    "TailFn",
    "check_scheduler",
    "execute_run",
    "map_seed",
    "run_campaign",
    "run_seed",
    "select_keys",
]

MapMode = Literal["per_scenario", "shared"]
MAP_MODES: tuple[str, ...] = ("per_scenario", "shared")
ProgressFn = Callable[[int, int], None]
TailFn = Callable[[tuple["RunOutcome", ...]], None]

_SCHEDULER_TIMEOUT_S = 10.0


def select_keys(values: Sequence[str], valid: Sequence[str], what: str) -> tuple[str, ...]:
    """Check a selection of keys and put it in the canonical order of ``valid``.

    Args:
        values: the keys asked for.
        valid: every key there is, in the order tables list them.
        what: the kind of key, for the message (``behaviour``).

    Returns:
        The selected keys, in ``valid``'s order.

    Raises:
        ValueError: empty, a duplicate, or an unknown key; the message lists the valid keys.
    """
    if not values:
        raise ValueError(f"needs at least one {what}; valid: {', '.join(valid)}")
    for v in values:
        if v not in valid:
            raise ValueError(f"unknown {what} {v!r}; valid: {', '.join(valid)}")
    if len(set(values)) != len(values):
        dup = next(v for v in values if list(values).count(v) > 1)
        raise ValueError(f"{what} {dup!r} given twice")
    return tuple(v for v in valid if v in values)


@dataclass(frozen=True, kw_only=True)
class CampaignSettings:
    """The ``campaign:`` section of a configuration file (command-line options override it).

    Attributes:
        scenarios: scenarios per behaviour (paper section 6: 20, 100 in all).
        behaviours: behaviour sets to run (:data:`BEHAVIOURS`).
        levels: information levels to run (:data:`planner.config.INFORMATION_LEVELS`).
        planners: planner modes to compare (:data:`planner.config.PLANNERS`).
        seed: S of the run seeds ``SeedSequence([S, behaviour index, scenario index])``.
        maps: ``per_scenario`` (a generated city per scenario) or ``shared`` (the ``map:``
            section's city for all).
        out: output directory.
    """

    scenarios: int = 20
    behaviours: tuple[str, ...] = BEHAVIOURS
    levels: tuple[str, ...] = INFORMATION_LEVELS
    planners: tuple[str, ...] = ("paper",)
    seed: int = 0
    maps: MapMode = "per_scenario"
    out: str = "runs/campaign"

    def __post_init__(self) -> None:
        if self.scenarios < 1:
            raise ConfigError("campaign.scenarios", f"must be >= 1, not {self.scenarios}")
        if self.seed < 0:
            raise ConfigError("campaign.seed", f"must be >= 0, not {self.seed}")
        if self.maps not in MAP_MODES:
            raise ConfigError("campaign.maps", f"{self.maps!r} is not one of {MAP_MODES}")
        for name, valid, what in (("behaviours", BEHAVIOURS, "behaviour"),
                                  ("levels", INFORMATION_LEVELS, "level"),
                                  ("planners", PLANNERS, "planner")):
            try:
                object.__setattr__(self, name, select_keys(getattr(self, name), valid, what))
            except ValueError as exc:
                raise ConfigError(f"campaign.{name}", str(exc)) from None


def run_seed(seed: int, behaviour_index: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of scenario ``index`` of behaviour ``behaviour_index`` (fresh)."""
    return np.random.SeedSequence([seed, behaviour_index, index])


def map_seed(seed: int, behaviour_index: int, index: int) -> np.random.SeedSequence:
    """The generated city's seed sequence: the run's sixth child (ScenarioStreams.sixth),
    beyond the five run_scenario draws from."""
    return ScenarioStreams.of(run_seed(seed, behaviour_index, index)).sixth


@dataclass(frozen=True)
class RunTask:
    """One run of the grid. ``trace``/``snapshot``: record the trace / the mid-run map."""

    planner: str
    behaviour: str
    level: str
    index: int
    trace: bool = False
    snapshot: bool = False


@dataclass(frozen=True, kw_only=True)
class Campaign:
    """Everything a run needs; picklable, so that it travels to pool and Dask workers once.

    Attributes:
        config: the planner configuration; each run sets its level and planner.
        vehicle: the simulated airframe.
        scenario: duration, UAV count, start distances, record length (behaviour per run).
        behaviours, levels, planners: the grid's keys, in table order.
        scenarios: scenarios per behaviour.
        seed: S.
        first: index of the first scenario; the campaign runs indices first .. first +
            scenarios - 1, so that any one scenario can be rerun alone.
        manhattan: generator parameters of the per-scenario cities.
        city: the one map of every scenario, or None for a generated city per scenario.
        traces: record every run's trace (otherwise only the sample run's).
        cache_dir: a directory for the visibility shadow-table rows shared across runs,
            processes and campaigns (gcs.visibility_cache), or None to keep them in
            memory only. The results are the same either way.
    """

    config: PlannerConfig
    vehicle: VehicleParams
    scenario: ScenarioSpec
    behaviours: tuple[str, ...]
    levels: tuple[str, ...]
    planners: tuple[str, ...]
    scenarios: int
    seed: int
    first: int = 0
    manhattan: ManhattanSpec = field(default_factory=ManhattanSpec)
    city: CityMap | None = None
    traces: bool = False
    cache_dir: str | None = None

    def __post_init__(self) -> None:
        check_target_models(self.config.target, self.scenario.target)
        select_keys(self.behaviours, BEHAVIOURS, "behaviour")
        select_keys(self.levels, INFORMATION_LEVELS, "level")
        select_keys(self.planners, PLANNERS, "planner")
        if self.scenarios < 1:
            raise ConfigError("campaign.scenarios", f"must be >= 1, not {self.scenarios}")
        if self.first < 0:
            raise ConfigError("--first", f"must be >= 0, not {self.first}")
        if self.steps < 1:
            raise ConfigError("scenario.duration", "is shorter than one time step")

    @property
    def steps(self) -> int:
        """Time steps per run."""
        return round(self.scenario.duration / self.config.dt)

    @property
    def n_runs(self) -> int:
        return len(self.planners) * len(self.behaviours) * self.scenarios * len(self.levels)

    @property
    def sample(self) -> RunTask:
        """The run the figures show: the first planner, a ``traffic_rules`` target if there is
        one (the paper's Fig. 6), the richest level run, the first scenario."""
        behaviour = "traffic_rules" if "traffic_rules" in self.behaviours else self.behaviours[0]
        return RunTask(self.planners[0], behaviour, self.levels[-1], self.first, True, True)

    @property
    def indices(self) -> range:
        """The scenario indices run for every behaviour."""
        return range(self.first, self.first + self.scenarios)

    def tasks(self) -> list[RunTask]:
        """Every run, in table order: behaviour, scenario, planner, level."""
        sample = self.sample
        out = []
        for b in self.behaviours:
            for i in self.indices:
                for p in self.planners:
                    for lv in self.levels:
                        is_sample = (p, b, lv, i) == (sample.planner, sample.behaviour,
                                                      sample.level, sample.index)
                        out.append(RunTask(p, b, lv, i, self.traces or is_sample, is_sample))
        return out

    def map_key(self, behaviour: str, index: int) -> tuple[str, int, int]:
        """Which city scenario (behaviour, index) drives on: equal keys, equal cities."""
        if self.city is not None:
            return ("shared", 0, 0)
        return ("generated", BEHAVIOURS.index(behaviour), index)

    def map_for(self, behaviour: str, index: int) -> CityMap:
        """The city of scenario (behaviour, index)."""
        if self.city is not None:
            return self.city
        ss = map_seed(self.seed, BEHAVIOURS.index(behaviour), index)
        return generate_manhattan(self.manhattan, np.random.default_rng(ss))


@dataclass(frozen=True, eq=False)
class RunOutcome:
    """What one run produced.

    Attributes:
        task: the run.
        visibility_ratio: fraction of steps with at least one UAV seeing the true target.
        uav_visibility: per UAV, the fraction of steps it saw the target.
        plan_step_s: (steps,) wall time of each planning step, s.
        wall_s: wall time of the whole run, s.
        trace: the trace columns (closed_loop.trace_columns) when recorded.
        snapshot: the mid-run probability map, for the sample run.
    """

    task: RunTask
    visibility_ratio: float
    uav_visibility: tuple[float, ...]
    plan_step_s: NDArray[np.float64]
    wall_s: float
    trace: dict[str, NDArray[np.float64]] | None = None
    snapshot: ProbabilityMap | None = None

    @property
    def steps(self) -> int:
        return int(self.plan_step_s.shape[0])


@dataclass(frozen=True, eq=False)
class CampaignResult:
    """Every outcome, in the order of :meth:`Campaign.tasks`, and the campaign's wall time."""

    campaign: Campaign
    outcomes: tuple[RunOutcome, ...]
    wall_s: float

    def outcome(self, task: RunTask) -> RunOutcome:
        for o in self.outcomes:
            if o.task == task:
                return o
        raise KeyError(task)


class CampaignInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`run_campaign`: a KeyboardInterrupt that carries the runs that
    had finished (``partial``, in :meth:`Campaign.tasks` order), so that they can be kept."""

    def __init__(self, partial: CampaignResult) -> None:
        super().__init__(f"{len(partial.outcomes)} of {partial.campaign.n_runs} runs finished")
        self.partial = partial


@dataclass(frozen=True, eq=False)
class _MapTables:
    city: CityMap
    visibility: VisibilityModel
    predictor: Predictor
    cache: VisibilityCache | None
    # The targets of the scenarios on this map, driven once and shared by their runs (every
    # level and planner of a scenario faces the same target): the latest _TRUTHS_PER_MAP.
    truths: OrderedDict[tuple[object, ...], TargetTruth] = field(default_factory=OrderedDict)


_local = threading.local()
_CACHE_SIZE = 4
_TRUTHS_PER_MAP = 4
# A map's tables on disk are rewritten after a run only when it added more than this fraction.
_CACHE_MIN_GROWTH = 0.1
# Every level uses the shadow tables. Level none asks V for about 5,000 cells per flight
# altitude on a Table 1 city (its disc of Eq. 16-20 covers buildings too); evaluating them with
# the exact kernel instead (shadow_bins=0, the same answers) was measured: it saves the none
# run's row filling but the informed levels then fill their own rows, and the four levels of a
# map cost as much or more (CPU time 22.8 s and 24.0 s against 20.6 s and 22.5 s for 16 runs).


def _tables(campaign: Campaign, behaviour: str, index: int) -> _MapTables:
    """The city and its precomputed visibility and prediction tables, cached per thread.

    Runs of one scenario reuse them; the key holds what the tables depend on, so a long-lived
    Dask worker serving several campaigns never mixes them up.
    """
    cache: OrderedDict[Any, _MapTables] | None = getattr(_local, "cache", None)
    if cache is None:
        cache = _local.cache = OrderedDict()
    cfg = campaign.config
    shared = campaign.city.content_hash if campaign.city is not None else None
    key = (campaign.map_key(behaviour, index), campaign.seed, repr(campaign.manhattan), shared,
           cfg.sensor.range, repr(cfg.prediction), repr(cfg.target), cfg.dt, campaign.cache_dir)
    tables = cache.get(key)
    if tables is None:
        city = campaign.map_for(behaviour, index)
        visibility = VisibilityModel.for_map(city, sensor_range=cfg.sensor.range)
        disk = VisibilityCache(campaign.cache_dir) if campaign.cache_dir is not None else None
        if disk is not None:
            n_uavs = campaign.scenario.n_uavs
            disk.load(visibility, [cfg.uav.altitude(i) for i in range(n_uavs)])
        tables = _MapTables(
            city=city,
            visibility=visibility,
            predictor=Predictor(city, params=cfg.prediction, target=cfg.target, dt=cfg.dt),
            cache=disk,
        )
        cache[key] = tables
        while len(cache) > _CACHE_SIZE:
            cache.popitem(last=False)
    else:
        cache.move_to_end(key)
    return tables


def _truth(tables: _MapTables, campaign: Campaign, spec: ScenarioSpec, index: int
           ) -> TargetTruth:
    """The target of scenario (spec.behaviour, index) on the map of ``tables``, driven on
    first use (run_scenario checks that it fits the run)."""
    key = (campaign.seed, spec.behaviour, index, repr(spec), campaign.config.dt)
    truth = tables.truths.get(key)
    if truth is None:
        seed = run_seed(campaign.seed, BEHAVIOURS.index(spec.behaviour), index)
        truth = simulate_target(tables.city, spec, seed, campaign.config.dt)
        tables.truths[key] = truth
        while len(tables.truths) > _TRUTHS_PER_MAP:
            tables.truths.popitem(last=False)
    return truth


def execute_run(campaign: Campaign, task: RunTask) -> RunOutcome:
    """Run one cell of the grid (what every worker calls)."""
    tables = _tables(campaign, task.behaviour, task.index)
    config = campaign.config.with_planner(task.planner).with_level(task.level)
    spec = dataclasses.replace(campaign.scenario, behaviour=task.behaviour)
    seed = run_seed(campaign.seed, BEHAVIOURS.index(task.behaviour), task.index)
    started = time.perf_counter()
    truth = _truth(tables, campaign, spec, task.index)
    result = run_scenario(
        tables.city, config, spec, seed,
        vehicle=campaign.vehicle,
        visibility=tables.visibility,
        predictor=tables.predictor,
        record_trace=task.trace,
        snapshot_step=campaign.steps // 2 if task.snapshot else None,
        truth=truth,
    )
    wall = time.perf_counter() - started
    if tables.cache is not None:
        # The first run on a map fills most of its rows; the levels after it add a few.
        tables.cache.save(tables.visibility, min_growth=_CACHE_MIN_GROWTH)
    per_uav = result.visible.mean(axis=0) if result.steps else np.zeros(spec.n_uavs)
    return RunOutcome(
        task=task,
        visibility_ratio=result.visibility_ratio,
        uav_visibility=tuple(float(v) for v in per_uav),
        plan_step_s=result.plan_step_s,
        wall_s=wall,
        trace=result.trace,
        snapshot=result.snapshot,
    )


# --- execution -------------------------------------------------------------------------------

_worker_campaign: Campaign | None = None


def _init_pool_worker(campaign: Campaign) -> None:
    global _worker_campaign
    _worker_campaign = campaign


def _pool_run(batch: list[tuple[int, RunTask]]) -> list[tuple[int, RunOutcome]]:
    assert _worker_campaign is not None, "pool worker started without its campaign"
    return [(i, execute_run(_worker_campaign, task)) for i, task in batch]


def _dask_run(campaign: Campaign, i: int, task: RunTask) -> tuple[int, RunOutcome]:
    return i, execute_run(campaign, task)


def _serial(
    campaign: Campaign, tasks: list[RunTask]
) -> Generator[tuple[int, RunOutcome], None, None]:
    for i, task in enumerate(tasks):
        yield i, execute_run(campaign, task)


def _batches(
    campaign: Campaign, tasks: list[RunTask], workers: int
) -> list[list[tuple[int, RunTask]]]:
    """The pool's units of work: every run on one map, while there are enough maps.

    A map's first run builds its tables and fills most of its shadow-table rows, the runs
    after it reuse them; runs of one map sent to different workers would build and fill
    them once per worker. With fewer maps than workers the runs go one by one, so that every
    worker has work. Order within a batch is table order (level ``none`` first).
    """
    groups: dict[tuple[str, int, int], list[tuple[int, RunTask]]] = {}
    for i, task in enumerate(tasks):
        groups.setdefault(campaign.map_key(task.behaviour, task.index), []).append((i, task))
    if len(groups) < workers:
        return [[item] for item in enumerate(tasks)]
    return list(groups.values())


def _start_method() -> str:
    """How the pool's workers start: ``fork`` on Linux while this process runs no other
    thread, else ``spawn``.

    A forked worker has the parent's modules already imported, so it starts at once instead
    of importing numpy, scipy and persense again (about 1.1 s of wall time before the first
    run, measured with two workers at load 3; forkserver with the campaign preloaded, 0.7 s).
    The pool forks its workers before its own management thread starts, and the outcome
    does not depend on how a worker started (its tables are keyed, its seeds per run). With
    other threads running (a fork copies their locks in whatever state they are) and on
    other platforms the workers are spawned: they start clean.
    """
    if sys.platform == "linux" and threading.active_count() == 1:
        return "fork"
    return "spawn"


def _pool(
    campaign: Campaign, tasks: list[RunTask], workers: int,
    on_idle: Callable[[], None] | None = None,
) -> Generator[tuple[int, RunOutcome], None, None]:
    """The runs on a local process pool, as they finish; ``on_idle`` is called once, after
    the outcomes received so far were yielded, when fewer units of work are left than
    workers (from then on a core idles until the end)."""
    batches = _batches(campaign, tasks, workers)
    n_procs = min(workers, len(batches))
    ctx = multiprocessing.get_context(_start_method())
    with ProcessPoolExecutor(max_workers=n_procs, mp_context=ctx,
                             initializer=_init_pool_worker, initargs=(campaign,)) as pool:
        pending: set[Future[list[tuple[int, RunOutcome]]]] = {
            pool.submit(_pool_run, batch) for batch in batches
        }
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield from fut.result()
                if on_idle is not None and len(pending) < n_procs:
                    on_idle()
                    on_idle = None
        finally:
            for fut in pending:
                fut.cancel()


def _probe(address: str) -> None:
    """Fail fast, with the reason, when nothing listens at ``tcp://host:port``."""
    host, _, port = address.removeprefix("tcp://").rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)),
                                      timeout=_SCHEDULER_TIMEOUT_S):
            pass
    except (OSError, ValueError) as exc:
        raise ConfigError("--scheduler", f"cannot reach {address}: {exc}") from None


def check_scheduler(address: str) -> None:
    """What :func:`run_campaign` checks of its ``scheduler`` before the first run, for a
    caller that must know before it prints anything: dask.distributed is installed and
    something listens at ``address`` (``tcp://host:port``).

    Raises:
        ConfigError: naming ``--scheduler``, with the reason.
    """
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise ConfigError("--scheduler", "needs dask.distributed "
                          "(pip install 'persense[distributed]')") from None
    _probe(address)


def _dask(
    campaign: Campaign, tasks: list[RunTask], address: str
) -> Generator[tuple[int, RunOutcome], None, None]:
    check_scheduler(address)
    import distributed

    dd: Any = distributed  # untyped library
    try:
        client = dd.Client(address, timeout=_SCHEDULER_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConfigError("--scheduler", f"cannot reach {address}: {exc}") from None
    with client:
        scattered = client.scatter(campaign, broadcast=True)
        futures = [client.submit(_dask_run, scattered, i, t, pure=False)
                   for i, t in enumerate(tasks)]
        try:
            for fut in dd.as_completed(futures, loop=client.loop):
                yield fut.result()
        finally:
            client.cancel(futures)


def run_campaign(
    campaign: Campaign,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: ProgressFn | None = None,
    tail: TailFn | None = None,
) -> CampaignResult:
    """Run the whole grid.

    Args:
        campaign: what to run.
        workers: processes of the local pool (None: every core; 1: in this process).
        scheduler: a Dask scheduler address (``tcp://host:port``); overrides ``workers``.
            Its workers need persense importable.
        progress: called with (runs done, runs in all) at the start and after every run.
        tail: with a local pool of several workers, called once in this thread with the
            outcomes received so far (in no particular order) when fewer units of work are
            left than workers: a core is free from then on, for work of the caller's own
            (the command draws the sample run's figures there). Not called otherwise.

    Returns:
        The outcomes in :meth:`Campaign.tasks` order, whatever order they finished in.

    Raises:
        ConfigError: ``workers`` < 1, or the scheduler is unreachable or dask is missing.
        CampaignInterrupted: Ctrl-C (KeyboardInterrupt) while running, with the runs done.
    """
    n_workers = (os.cpu_count() or 1) if workers is None else workers
    if n_workers < 1:
        raise ConfigError("--workers", f"must be >= 1, not {n_workers}")
    tasks = campaign.tasks()
    started = time.perf_counter()
    if progress is not None:
        progress(0, len(tasks))
    if scheduler is not None:
        stream = _dask(campaign, tasks, scheduler)
    elif n_workers == 1:
        stream = _serial(campaign, tasks)
    else:
        stream = _pool(campaign, tasks, n_workers, None if tail is None else (
            lambda: tail(tuple(o for o in outcomes if o is not None))))
    outcomes: list[RunOutcome | None] = [None] * len(tasks)
    try:
        for done, (i, outcome) in enumerate(stream, start=1):
            outcomes[i] = outcome
            if progress is not None:
                progress(done, len(tasks))
    except KeyboardInterrupt:
        stream.close()  # the pool's workers are stopped before the runs are handed back
        finished = tuple(o for o in outcomes if o is not None)
        raise CampaignInterrupted(
            CampaignResult(campaign, finished, time.perf_counter() - started)) from None
    wall = time.perf_counter() - started
    assert all(o is not None for o in outcomes)
    return CampaignResult(campaign, tuple(o for o in outcomes if o is not None), wall)
