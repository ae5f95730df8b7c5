"""The cooperative planner: the joint objective's known answer, limits, determinism, modes."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike, NDArray

from gcs.cli import main
from gcs.settings import load_settings
from planner._coop_sequences import sequence_paths, sequence_table
from planner._coop_visibility import map_entries, visibility_matrix
from planner.citymap import CityMap
from planner.config import CooperativeParams, GuidanceParams, PlannerConfig, UavParams
from planner.cooperative import plan_cooperative
from planner.errors import ConfigError
from planner.guidance import GuidanceResult, plan_guidance
from planner.kinematics import UavState, step_uav
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.session import PlannerSession
from planner.tracking import Detection
from planner.visibility import VisibilityModel

UAV = UavParams()
GUIDANCE = GuidanceParams(planner="cooperative")
H = GUIDANCE.cooperative.horizon


@dataclass(frozen=True, eq=False)
class StaticMap:
    """A hand-built probability map: the same cells and probabilities at every step."""

    prob: NDArray[np.float64]
    cell_xy: NDArray[np.float64]

    @classmethod
    def of(cls, steps: int, cells: list[tuple[float, float]], probs: list[float]) -> StaticMap:
        return cls(np.tile(probs, (steps, 1)), np.tile(np.array(cells), (steps, 1, 1)))


class HalfPlanes:
    """A hand-made Eq. 45: a UAV sees exactly the targets on its own side of y = 0."""

    def visible(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> NDArray[np.bool_]:
        u, t = np.asarray(uav_xyz, dtype=float), np.asarray(target_xy, dtype=float)
        return np.asarray((u[..., 1] > 0.0) == (t[..., 1] > 0.0))


# Two branches, A north of y = 0 (P = 0.6) and B south of it (P = 0.4), far to the east.
BRANCHES = [(1500.0, 200.0), (1500.0, -200.0)], [0.6, 0.4]
# UAV 1 north of the line, UAV 2 south of it and 400 m behind (no collision penalty), both
# flying east.
SPLIT_UAVS = [UavState(uav_id=1, x=0.0, y=60.0, z=100.0, psi=math.pi / 2, speed=29.0),
              UavState(uav_id=2, x=-400.0, y=-60.0, z=110.0, psi=math.pi / 2, speed=29.0)]


def test_joint_objective_splits_the_uavs_where_the_paper_stacks_them() -> None:
    # The paper's sum of individual losses (Eq. 51): UAV 2 sees B (miss 0.6 a step) unless
    # it crosses to A's side, which a full left turn does in about 4 s (y = -60 + 100·(1 −
    # cos 0.29t) > 0), after which it misses only 0.4: 4·0.6 + 3·0.4 = 3.6 < 7·0.6 = 4.2, so
    # it joins UAV 1 on A. Jointly, the two sides already see every branch at every step
    # (Σ P·Π(1 − V) = 0); stacking would leave B unwatched, 0.4 a step.
    paper = plan_guidance(SPLIT_UAVS, StaticMap.of(7, *BRANCHES), HalfPlanes(), uav=UAV,
                          params=GuidanceParams(), dt=1.0)
    assert paper.paths[0, -1, 1] > 0.0 and paper.paths[1, -1, 1] > 0.0  # both on A's side

    coop = plan_cooperative(SPLIT_UAVS, StaticMap.of(H, *BRANCHES), HalfPlanes(), uav=UAV,
                            params=GUIDANCE, dt=1.0).guidance
    assert np.all(coop.paths[0, :, 1] > 0.0)  # UAV 1 watches A all along
    assert np.all(coop.paths[1, :, 1] < 0.0)  # UAV 2 watches B all along
    assert coop.costs["visibility"] == 0.0
    assert coop.predicted_visibility == pytest.approx(1.0)
    # Each UAV's own expected loss over the horizon: Σ_m of the branch it does not see.
    np.testing.assert_allclose(coop.visibility_loss, [0.4 * H, 0.6 * H])


def test_joint_visibility_cost_is_sum_of_p_times_product_of_misses() -> None:
    # One UAV on each side but both branches north: only UAV 1 can see them, and the joint
    # loss of the chosen plan is Σ_m Σ_c P·Π_i (1 − V_i), recomputed here from the paths.
    cells, probs = [(800.0, 150.0), (800.0, 400.0)], [0.7, 0.3]
    plan = plan_cooperative(SPLIT_UAVS, StaticMap.of(H, cells, probs), HalfPlanes(), uav=UAV,
                            params=GUIDANCE, dt=1.0).guidance
    north = plan.paths[:, :, 1] > 0.0  # (N, H): the UAV sees both cells
    expected = float(np.sum(np.prod(~north, axis=0)) * 1.0)  # P sums to 1 per step
    assert plan.costs["visibility"] == pytest.approx(expected)
    assert plan.cost == pytest.approx(sum(plan.costs.values()))


class Blind:
    """A hand-made Eq. 45 under which nothing is ever seen."""

    def visible(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> NDArray[np.bool_]:
        shape = np.broadcast_shapes(np.shape(uav_xyz)[:-1], np.shape(target_xy)[:-1])
        return np.zeros(shape, dtype=bool)


def test_joint_terminal_value_sends_the_uavs_to_different_branches() -> None:
    # Nothing is visible within the horizon; the target ends at A (north-east, P = 0.6) or
    # B (south-east, 0.4). Each UAV's own terminal value draws both towards A; the joint
    # one (distance to the nearest lead point) sends one UAV to each branch.
    uavs = [UavState(uav_id=1, x=0.0, y=60.0, z=100.0, psi=math.pi / 2, speed=29.0),
            UavState(uav_id=2, x=0.0, y=-60.0, z=110.0, psi=math.pi / 2, speed=29.0)]
    branches = StaticMap.of(H, [(700.0, 500.0), (700.0, -500.0)], [0.6, 0.4])

    def final_y(joint: float, own: float) -> NDArray[np.float64]:
        coop = dataclasses.replace(GUIDANCE.cooperative, joint_terminal_weight=joint,
                                   terminal_weight=own)
        plan = plan_cooperative(uavs, branches, Blind(), uav=UAV, dt=1.0,
                                params=dataclasses.replace(GUIDANCE, cooperative=coop))
        return np.asarray(plan.guidance.paths[:, -1, 1])

    own = final_y(0.0, 1.0)
    assert own[1] > uavs[1].y  # UAV 2 turns north, towards the likelier A
    joint = final_y(1.0, 0.0)
    assert joint[0] > 150.0 and joint[1] < -150.0  # one UAV per branch
    # Three UAVs: coordinate descent on the same joint terminal value spreads them too.
    three = [*uavs, UavState(uav_id=3, x=-300.0, y=0.0, z=120.0, psi=math.pi / 2,
                             speed=29.0)]
    coop = dataclasses.replace(GUIDANCE.cooperative, joint_terminal_weight=1.0,
                               terminal_weight=0.0)
    plan = plan_cooperative(three, branches, Blind(), uav=UAV, dt=1.0,
                            params=dataclasses.replace(GUIDANCE, cooperative=coop)).guidance
    assert plan.search == "coordinate"
    ends = plan.paths[:, -1, 1]
    assert ends.max() > 150.0 and ends.min() < -150.0


def test_visibility_matrix_equals_the_exact_kernel(table1_city: CityMap) -> None:
    # The shadow-table look-up of planner._coop_visibility never changes an answer: on a
    # fresh model (no rows yet: everything goes to the exact kernel, which fills them), then
    # again (most pairs answered from the rows), and with a UAV at an altitude without a
    # table, against the exact kernel alone (shadow_bins = 0). Cells: road, off-road, next
    # to buildings, and points that are not cell centres.
    vis = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    exact = VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=0)
    coop = GUIDANCE.cooperative
    base = sequence_table(coop.segment_steps, coop.segment_fractions)
    warm = np.linspace(-1.0, 1.0, H)[None, :]
    fractions = np.concatenate([base, warm])[None].repeat(3, axis=0)
    uavs = [UavState(uav_id=0, x=420.0, y=380.0, z=100.0, psi=0.3, speed=29.0),
            UavState(uav_id=1, x=610.0, y=505.0, z=110.0, psi=-2.0, speed=29.0),
            UavState(uav_id=2, x=500.0, y=450.0, z=100.0, psi=1.0, speed=29.0)]
    paths = sequence_paths(uavs, fractions * UAV.psi_rate_max, 1.0)
    rng = np.random.default_rng(3)
    grid = table1_city.cells
    road = grid.centres[rng.choice(grid.road_cells, (H, 10))]
    anywhere = grid.centres[rng.integers(0, grid.n_cells, (H, 10))]
    off_centre = road[:, :3] + rng.uniform(-4.0, 4.0, (H, 3, 2))
    cells = np.concatenate([road, anywhere, off_centre], axis=1)
    entries = map_entries(StaticMap(np.full((H, 23), 1 / 23), cells))
    direct = exact.visible(paths[:, :, entries.step, :], entries.xy[None, None])
    for _ in range(2):
        got = visibility_matrix(paths, entries, vis)
        np.testing.assert_array_equal(got, direct.astype(float))
    assert 0.05 < direct.mean() < 0.95
    higher = paths.copy()
    higher[2, :, :, 2] = 123.4  # no table at this altitude yet
    got = visibility_matrix(higher, entries, vis)
    direct = exact.visible(higher[:, :, entries.step, :], entries.xy[None, None])
    np.testing.assert_array_equal(got, direct.astype(float))


def test_map_entries_grid_keeps_each_steps_mass_at_cell_centres(table1_city: CityMap) -> None:
    rng = np.random.default_rng(4)
    cells = table1_city.cells.centres[rng.choice(table1_city.cells.road_cells, (H, 9))]
    prob = rng.dirichlet(np.ones(9), H)
    entries = map_entries(StaticMap(prob, cells), grid=20.0)
    per_step = np.bincount(entries.step, weights=entries.prob, minlength=H)
    np.testing.assert_allclose(per_step, 1.0)
    assert np.all(np.diff(entries.step) >= 0)
    # Every entry sits at one of its step's cell centres.
    for k in range(entries.prob.size):
        assert np.min(np.abs(cells[entries.step[k]] - entries.xy[k]).sum(axis=1)) == 0.0


@settings(max_examples=25, deadline=None)
@given(
    x=st.floats(-500, 1500), y=st.floats(-500, 1500), psi=st.floats(-4, 4),
    previous=st.lists(st.floats(-1, 1), min_size=H, max_size=H),
    seed=st.integers(0, 2**16),
)
def test_every_command_is_within_u_max(
    x: float, y: float, psi: float, previous: list[float], seed: int
) -> None:
    rng = np.random.default_rng(seed)
    uavs = [UavState(uav_id=0, x=x, y=y, z=100.0, psi=psi, speed=29.0),
            UavState(uav_id=1, x=y, y=x, z=110.0, psi=-psi, speed=29.0)]
    cells = rng.uniform(0.0, 1000.0, (H, 5, 2))
    prob = rng.dirichlet(np.ones(5), H)
    plan = plan_cooperative(uavs, StaticMap(prob, cells), HalfPlanes(), uav=UAV,
                            params=GUIDANCE, dt=1.0,
                            previous={0: np.asarray(previous), 1: -np.asarray(previous)})
    assert np.all(np.abs(plan.guidance.psi_rates) <= UAV.psi_rate_max + 1e-12)
    assert np.all(np.abs(plan.guidance.psi_rates * 29.0) <= UAV.u_max + 1e-9)
    assert np.all(np.abs(plan.fractions) <= 1.0)


def cooperative_config() -> PlannerConfig:
    return PlannerConfig().with_planner("cooperative")


def fly(
    city: CityMap, config: PlannerConfig, steps: int, seed: int
) -> tuple[list[list[float]], list[GuidanceResult]]:
    """Closed loop over Eq. 10 chasing a target driving east along y = 500 at 8 m/s.

    Returns each step's heading rates and guidance results.
    """
    session = PlannerSession(city, config, seed=seed)
    vis = VisibilityModel.for_map(city, sensor_range=config.sensor.range)
    uavs = [UavState(uav_id=1, x=300.0, y=300.0, z=100.0, psi=0.0, speed=29.0),
            UavState(uav_id=2, x=-100.0, y=700.0, z=110.0, psi=2.0, speed=29.0)]
    session.cue(0.0, (100.0, 500.0), (8.0, 0.0))
    rng = np.random.default_rng(seed + 1)
    rates, results = [], []
    for k in range(steps):
        x, y = 100.0 + 8.0 * k, 500.0
        seen = vis.visible(np.array([[u.x, u.y, u.z] for u in uavs]),
                           np.broadcast_to([x, y], (2, 2)))
        dets = [Detection(t=float(k), x=x + rng.normal(0, 3), y=y + rng.normal(0, 3),
                          source=u.uav_id) for u, s in zip(uavs, seen, strict=True) if s]
        plan = session.step(float(k), uavs, dets)
        assert plan.guidance is not None
        rates.append([c.psi_rate for c in plan.commands])
        results.append(plan.guidance)
        for c in plan.commands:
            assert abs(c.lateral_accel) <= config.uav.u_max + 1e-9
        uavs = [UavState(uav_id=u.uav_id, x=float(nx), y=float(ny), z=u.z, psi=float(p),
                         speed=u.speed)
                for u, c in zip(uavs, plan.commands, strict=True)
                for nx, ny, p in [step_uav(u.x, u.y, u.psi, u.speed, c.psi_rate, config.dt)]]
    return rates, results


def test_same_seed_same_commands_and_the_paper_s_result_type(table1_city: CityMap) -> None:
    a, results = fly(table1_city, cooperative_config(), 25, seed=5)
    b, _ = fly(table1_city, cooperative_config(), 25, seed=5)
    assert a == b
    for r in results:
        assert type(r) is GuidanceResult
        assert r.success
        assert r.psi_rates.shape == (2,) and r.choice.shape == (2,)
        assert r.paths.shape == (2, H, 3)
        assert 0.0 <= r.predicted_visibility <= 1.0
        assert set(r.costs) == {"visibility", "control", "collision", "redundancy", "terminal"}
    # The UAVs find the target and the planner predicts keeping it.
    assert results[-1].predicted_visibility > 0.5


# The paper mode's Eq. 49 choices of this flight (session seed 5, 40 steps), recorded from the
# planner before the cooperative mode existed: adding it must not change them. Recorded with
# the defaults of then, W2 = 0.1 on the city of F_b read as 80 % of the lot's area, which the
# test keeps.
PAPER_CHOICES = [
    [4, 8], [6, 5], [6, 8], [7, 7], [7, 8], [6, 8], [6, 7], [6, 8], [6, 7], [6, 8], [5, 8],
    [4, 8], [4, 8], [4, 8], [4, 8], [4, 8], [8, 8], [8, 7], [8, 7], [8, 7], [8, 6], [8, 6],
    [8, 4], [4, 4], [4, 4], [4, 6], [4, 5], [8, 4], [5, 4], [7, 4], [7, 4], [6, 4], [7, 4],
    [6, 4], [7, 5], [6, 5], [7, 7], [7, 6], [5, 7], [6, 6],
]


def test_paper_mode_commands_are_unchanged() -> None:
    city = generate_manhattan(ManhattanSpec(occupancy=0.8), np.random.default_rng(7))
    config = PlannerConfig(guidance=GuidanceParams(w2=0.1))
    _, results = fly(city, config, 40, seed=5)
    assert [[int(c) for c in r.choice] for r in results] == PAPER_CHOICES
    assert all(r.paths.shape == (2, 7, 3) for r in results)


def test_set_planner_switches_a_running_session(table1_city: CityMap) -> None:
    session = PlannerSession(table1_city, PlannerConfig(), seed=1)
    session.cue(0.0, (100.0, 500.0), (8.0, 0.0))
    uavs = [UavState(uav_id=1, x=300.0, y=400.0, z=100.0, psi=0.0, speed=29.0)]
    assert session.step(0.0, uavs).guidance.paths.shape == (1, 7, 3)  # type: ignore[union-attr]
    session.set_planner("cooperative")
    plan = session.step(1.0, uavs)
    assert plan.guidance is not None and plan.guidance.paths.shape == (1, H, 3)
    assert plan.prediction is not None and plan.prediction.horizon == H


def test_config_file_selects_the_cooperative_planner(tmp_path: Path) -> None:
    path = tmp_path / "coop.yaml"
    path.write_text("planner: {guidance: {planner: cooperative, "
                    "cooperative: {segment_steps: [4, 4, 4], "
                    "segment_fractions: [[-1, 0, 1], [-1, 0, 1], [0]]}}}\n")
    cfg = load_settings(path).planner
    assert cfg.guidance.planner == "cooperative"
    assert cfg.guidance.cooperative == CooperativeParams(
        segment_steps=(4, 4, 4), segment_fractions=((-1.0, 0.0, 1.0), (-1.0, 0.0, 1.0), (0.0,)))
    assert cfg.guidance.cooperative.horizon == 12
    bad = tmp_path / "bad.yaml"
    bad.write_text("planner: {guidance: {cooperative: {segment_steps: [3]}}}\n")
    with pytest.raises(ConfigError, match="segment_steps"):
        load_settings(bad)


def test_campaign_cli_compares_both_planners(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["campaign", "--planner", "paper,cooperative", "--scenarios", "1",
                   "--behaviours", "random", "--levels", "all", "--duration", "8",
                   "--workers", "1", "--out", str(tmp_path)])
    assert status == 0
    out = capsys.readouterr().out
    assert "planner paper" in out and "planner cooperative" in out
    table = (tmp_path / "table2.md").read_text()
    assert "`paper`" in table and "`cooperative`" in table


@pytest.mark.parametrize(
    ("change", "field"),
    [({"discount": 0.0}, "guidance.cooperative.discount"),
     ({"segment_steps": (3,)}, "guidance.cooperative.segment_steps"),
     ({"segment_steps": (0, 9)}, "guidance.cooperative.segment_steps[0]"),
     ({"segment_fractions": ((1.5,), (0.0,))}, "guidance.cooperative.segment_fractions[0][0]"),
     ({"terminal_weight": -1.0}, "guidance.cooperative.terminal_weight"),
     ({"joint_terminal_weight": -1.0}, "guidance.cooperative.joint_terminal_weight")],
)
def test_cooperative_params_are_validated(change: dict[str, object], field: str) -> None:
    coop = dataclasses.replace(CooperativeParams(), **change)  # type: ignore[arg-type]
    with pytest.raises(ConfigError) as info:
        PlannerConfig(guidance=dataclasses.replace(GUIDANCE, cooperative=coop))
    assert info.value.field == field


def test_three_uavs_are_searched_by_coordinate_descent_on_the_joint_objective() -> None:
    # A third UAV north of the line, far behind: every branch is already watched, so the
    # joint loss stays 0 whatever it does, and UAV 2 still holds B.
    uavs = [*SPLIT_UAVS,
            UavState(uav_id=3, x=-900.0, y=80.0, z=120.0, psi=math.pi / 2, speed=29.0)]
    plan = plan_cooperative(uavs, StaticMap.of(H, *BRANCHES), HalfPlanes(), uav=UAV,
                            params=GUIDANCE, dt=1.0).guidance
    assert plan.search == "coordinate"
    assert plan.costs["visibility"] == 0.0
    assert np.all(plan.paths[1, :, 1] < 0.0)
    single = plan_cooperative(uavs[1:2], StaticMap.of(H, *BRANCHES), HalfPlanes(), uav=UAV,
                              params=GUIDANCE, dt=1.0).guidance
    # Alone, UAV 2 crosses to the likelier branch A before the horizon ends.
    assert single.search == "exhaustive" and single.paths[0, -1, 1] > 0.0


class Everywhere:
    """A hand-made Eq. 45 under which every UAV sees every cell."""

    def visible(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> NDArray[np.bool_]:
        u, t = np.asarray(uav_xyz, dtype=float), np.asarray(target_xy, dtype=float)
        return np.ones(np.broadcast_shapes(u.shape[:-1], t.shape[:-1]), dtype=bool)


def test_a_map_whose_rows_round_above_one_still_reports_a_probability() -> None:
    # 0.4 + 0.4 + 0.2 is 1, but seven (or twelve) such rows sum to 1.0000000000000002 per
    # step in floating point: a map that every UAV sees whole must predict a visibility of
    # exactly 1, not a hair above it.
    probs = [0.4, 0.4, 0.2]
    cells = [(0.0, 0.0), (300.0, 0.0), (0.0, 300.0)]
    assert np.tile(probs, (7, 1)).sum() / 7 > 1.0
    paper = plan_guidance(SPLIT_UAVS, StaticMap.of(7, cells, probs), Everywhere(), uav=UAV,
                          params=GuidanceParams(), dt=1.0)
    coop = plan_cooperative(SPLIT_UAVS, StaticMap.of(H, cells, probs), Everywhere(), uav=UAV,
                            params=GUIDANCE, dt=1.0).guidance
    assert paper.predicted_visibility == 1.0
    assert coop.predicted_visibility == 1.0


@settings(max_examples=40, deadline=None)
@given(
    weights=st.lists(st.floats(1e-6, 1.0), min_size=1, max_size=12),
    xy=st.lists(st.tuples(st.floats(-800, 800), st.floats(-800, 800)), min_size=12,
                max_size=12),
    uavs=st.lists(st.tuples(st.floats(-600, 600), st.floats(-600, 600), st.floats(-4, 4)),
                  min_size=1, max_size=3),
    everywhere=st.booleans(),
)
def test_predicted_visibility_is_a_probability_for_any_map_and_states(
    weights: list[float], xy: list[tuple[float, float]],
    uavs: list[tuple[float, float, float]], everywhere: bool,
) -> None:
    probs = (np.asarray(weights) / np.sum(weights)).tolist()  # a row sums to 1 up to rounding
    cells = xy[: len(probs)]
    states = [UavState(uav_id=i + 1, x=x, y=y, z=100.0 + 10.0 * i, psi=psi, speed=29.0)
              for i, (x, y, psi) in enumerate(uavs)]
    vis = Everywhere() if everywhere else HalfPlanes()
    paper = plan_guidance(states, StaticMap.of(7, cells, probs), vis, uav=UAV,
                          params=GuidanceParams(), dt=1.0)
    coop = plan_cooperative(states, StaticMap.of(H, cells, probs), vis, uav=UAV,
                            params=GUIDANCE, dt=1.0).guidance
    for r in (paper, coop):
        assert 0.0 <= r.predicted_visibility <= 1.0
        if everywhere:
            assert r.predicted_visibility == pytest.approx(1.0)


@settings(max_examples=8, deadline=None)
@given(
    city_seed=st.integers(0, 2**16), session_seed=st.integers(0, 2**16),
    planner=st.sampled_from(["paper", "cooperative"]),
    uav=st.tuples(st.floats(-300, 1300), st.floats(-300, 1300), st.floats(-4, 4)),
    target=st.tuples(st.floats(0, 1000), st.floats(0, 1000)),
)
def test_predicted_visibility_is_a_probability_on_generated_cities(
    city_seed: int, session_seed: int, planner: str, uav: tuple[float, float, float],
    target: tuple[float, float],
) -> None:
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(city_seed))
    session = PlannerSession(city, PlannerConfig().with_planner(planner), seed=session_seed)
    states = [UavState(uav_id=1, x=uav[0], y=uav[1], z=100.0, psi=uav[2], speed=29.0),
              UavState(uav_id=2, x=uav[1], y=uav[0], z=110.0, psi=-uav[2], speed=29.0)]
    session.cue(0.0, target, (8.0, 0.0))
    for k in range(3):
        plan = session.step(float(k), states)
        assert plan.guidance is not None
        assert 0.0 <= plan.guidance.predicted_visibility <= 1.0
