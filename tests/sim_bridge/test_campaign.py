"""The campaign engine: seeds, maps, common random numbers, the grid and its summary."""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from planner.config import INFORMATION_LEVELS, PlannerConfig, TargetParams, dataclass_from_mapping
from planner.errors import ConfigError
from planner.manhattan import ManhattanSpec, generate_manhattan
from sim_bridge.campaign import (
    Campaign,
    CampaignResult,
    CampaignSettings,
    RunOutcome,
    RunTask,
    _batches,
    _start_method,
    execute_run,
    map_seed,
    run_campaign,
    run_seed,
    select_keys,
)
from sim_bridge.campaign_report import (
    SUMMARY_KEYS,
    SampleFigures,
    format_tables,
    summarise,
    table_markdown,
    write_outputs,
)
from sim_bridge.closed_loop import ScenarioSpec, run_scenario, simulate_target, trace_columns
from sim_bridge.target import BEHAVIOURS, TargetDynamics
from sim_bridge.vehicle import VehicleParams


def _campaign(**kw: object) -> Campaign:
    base: dict[str, object] = dict(
        config=PlannerConfig(), vehicle=VehicleParams(), scenario=ScenarioSpec(duration=20.0),
        behaviours=("traffic_rules",), levels=INFORMATION_LEVELS, planners=("paper",),
        scenarios=1, seed=3,
    )
    base.update(kw)
    return Campaign(**base)  # type: ignore[arg-type]


# --- keys and settings -----------------------------------------------------------------------

def test_select_keys_puts_a_selection_in_table_order() -> None:
    assert select_keys(["all", "none"], INFORMATION_LEVELS, "level") == ("none", "all")


@pytest.mark.parametrize(("values", "message"), [
    ([], "needs at least one level; valid: none, dynamics, road, all"),
    (["none", "most"], "unknown level 'most'; valid: none, dynamics, road, all"),
    (["road", "road"], "level 'road' given twice"),
])
def test_select_keys_rejects_bad_selections(values: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        select_keys(values, INFORMATION_LEVELS, "level")


def test_campaign_section_is_validated_field_by_field() -> None:
    cs = dataclass_from_mapping(CampaignSettings, {"scenarios": 3, "levels": ["all", "none"]},
                                "campaign")
    assert (cs.scenarios, cs.levels, cs.behaviours) == (3, ("none", "all"), BEHAVIOURS)
    with pytest.raises(ConfigError, match="campaign.maps"):
        dataclass_from_mapping(CampaignSettings, {"maps": "every"}, "campaign")
    with pytest.raises(ConfigError, match=r"campaign.behaviours.*valid: random"):
        dataclass_from_mapping(CampaignSettings, {"behaviours": ["zigzag"]}, "campaign")
    with pytest.raises(ConfigError, match="campaign.scenarios"):
        dataclass_from_mapping(CampaignSettings, {"scenarios": 0}, "campaign")


# --- seeds and maps ----------------------------------------------------------------------------

def test_run_seed_is_the_issue_s_seed_sequence() -> None:
    ss = run_seed(7, 2, 11)
    assert ss.entropy == np.random.SeedSequence([7, 2, 11]).entropy
    assert ss.spawn_key == ()


def test_map_seed_is_a_stream_the_closed_loop_does_not_use() -> None:
    # run_scenario spawns five children (target, UAVs, noise, planner, record).
    loop_keys = {c.spawn_key for c in run_seed(7, 2, 11).spawn(5)}
    ms = map_seed(7, 2, 11)
    assert ms.spawn_key == (5,)
    assert ms.spawn_key not in loop_keys
    assert ms.entropy == run_seed(7, 2, 11).entropy


def test_each_scenario_has_its_own_city_and_its_levels_share_it() -> None:
    c = _campaign(behaviours=("random", "traffic_rules"), scenarios=2)
    hashes = {(b, i): c.map_for(b, i).content_hash for b in c.behaviours for i in range(2)}
    assert len(set(hashes.values())) == 4
    assert c.map_for("random", 1).content_hash == hashes[("random", 1)]
    expected = generate_manhattan(ManhattanSpec(), np.random.default_rng(map_seed(3, 0, 1)))
    assert hashes[("random", 1)] == expected.content_hash


def test_a_shared_city_serves_every_scenario() -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=4), np.random.default_rng(1))
    c = _campaign(city=city, behaviours=("random", "decelerating"), scenarios=2)
    assert {c.map_for(b, i) for b in c.behaviours for i in range(2)} == {city}


# --- the grid ------------------------------------------------------------------------------

def test_tasks_cover_the_grid_in_table_order_with_one_sample() -> None:
    c = _campaign(behaviours=("random", "decelerating"), scenarios=2, levels=("none", "all"))
    tasks = c.tasks()
    assert len(tasks) == c.n_runs == 8
    assert [(t.behaviour, t.index, t.level) for t in tasks[:3]] == [
        ("random", 0, "none"), ("random", 0, "all"), ("random", 1, "none")]
    samples = [t for t in tasks if t.snapshot]
    assert samples == [RunTask("paper", "random", "all", 0, True, True)]
    assert [t for t in tasks if t.trace] == samples


def test_first_shifts_the_scenario_indices_and_the_sample() -> None:
    c = _campaign(scenarios=2, first=3, levels=("all",))
    assert [t.index for t in c.tasks()] == [3, 4]
    assert c.sample.index == 3
    with pytest.raises(ConfigError, match="--first"):
        _campaign(first=-1)


def test_campaign_rejects_a_run_shorter_than_one_step() -> None:
    with pytest.raises(ConfigError, match="scenario.duration"):
        _campaign(scenario=ScenarioSpec(duration=0.4))


def test_a_run_reproduces_on_its_own_from_its_seed() -> None:
    c = _campaign(behaviours=("decelerating",), levels=("road",))
    task = RunTask("paper", "decelerating", "road", 0)
    out = execute_run(c, task)
    b = BEHAVIOURS.index("decelerating")
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(map_seed(3, b, 0)))
    direct = run_scenario(city, PlannerConfig().with_level("road"),
                          ScenarioSpec(behaviour="decelerating", duration=20.0),
                          np.random.SeedSequence([3, b, 0]))
    assert out.visibility_ratio == direct.visibility_ratio
    assert out.uav_visibility == tuple(direct.visible.mean(axis=0))


def test_a_target_driven_in_advance_flies_the_same_run() -> None:
    b = BEHAVIOURS.index("random")
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(map_seed(3, b, 0)))
    spec = ScenarioSpec(behaviour="random", duration=30.0)
    config = PlannerConfig().with_level("all")
    truth = simulate_target(city, spec, np.random.SeedSequence([3, b, 0]), config.dt)
    runs = [run_scenario(city, config, spec, np.random.SeedSequence([3, b, 0]),
                         record_trace=True, truth=given) for given in (None, truth, truth)]
    assert runs[0].trace is not None and runs[0].visible.any()
    for other in runs[1:]:
        assert other.trace is not None
        for col, values in runs[0].trace.items():
            assert np.array_equal(other.trace[col], values), col
        assert np.array_equal(other.visible, runs[0].visible)
    # A target driven for another seed, behaviour, length or city is refused.
    for seed, s, c in ((np.random.SeedSequence([3, b, 1]), spec, city),
                       (np.random.SeedSequence([3, b, 0]),
                        dataclasses.replace(spec, behaviour="traffic_rules"), city),
                       (np.random.SeedSequence([3, b, 0]),
                        dataclasses.replace(spec, duration=20.0), city),
                       (np.random.SeedSequence([3, b, 0]),  # another simulated target
                        dataclasses.replace(spec, target=TargetDynamics(stop_probability=0.0)),
                        city),
                       (np.random.SeedSequence([3, b, 0]), spec,
                        generate_manhattan(ManhattanSpec(), np.random.default_rng(1)))):
        with pytest.raises(ValueError, match="truth"):
            run_scenario(c, config, s, seed, truth=truth)


def test_levels_of_one_scenario_face_the_same_target_and_uav_starts() -> None:
    c = _campaign(traces=True)
    result = run_campaign(c, workers=1)
    traces = [o.trace for o in result.outcomes]
    assert all(t is not None for t in traces) and len(traces) == 4
    first = traces[0]
    assert first is not None
    for t in traces[1:]:
        assert t is not None
        np.testing.assert_array_equal(t["target_x"], first["target_x"])
        np.testing.assert_array_equal(t["target_y"], first["target_y"])
        for col in ("uav0_x", "uav0_y", "uav0_psi", "uav1_x", "uav1_y", "uav1_psi"):
            assert t[col][0] == first[col][0]
    # The planner does act on its information: the UAVs' paths differ between levels.
    assert any(not np.array_equal(t["uav0_x"], first["uav0_x"]) for t in traces[1:]
               if t is not None)
    assert set(first) == set(trace_columns(2))


def test_progress_reports_every_run() -> None:
    calls: list[tuple[int, int]] = []
    run_campaign(_campaign(levels=("none", "all"), scenario=ScenarioSpec(duration=5.0)),
                 workers=1, progress=lambda d, n: calls.append((d, n)))
    assert calls == [(0, 2), (1, 2), (2, 2)]


def test_a_pool_sends_each_map_s_runs_to_one_worker_with_the_serial_outcomes(
        tmp_path: Path) -> None:
    c = _campaign(behaviours=("random", "traffic_rules"), levels=("none", "all"), traces=True,
                  scenario=ScenarioSpec(duration=10.0))
    tasks = c.tasks()
    batches = _batches(c, tasks, 2)
    assert [[i for i, _ in batch] for batch in batches] == [[0, 1], [2, 3]]
    assert all(len({(t.behaviour, t.index) for _, t in batch}) == 1 for batch in batches)
    # Fewer maps than workers: one run at a time, so that every worker has work.
    assert [len(batch) for batch in _batches(c, tasks, 3)] == [1, 1, 1, 1]
    tails: list[tuple[RunOutcome, ...]] = []
    serial = run_campaign(c, workers=1, tail=tails.append)
    assert tails == []  # in-process: no core is left idle
    pool = run_campaign(c, workers=2, tail=tails.append)
    for a, p in zip(serial.outcomes, pool.outcomes, strict=True):
        assert a.task == p.task and a.visibility_ratio == p.visibility_ratio
        assert a.trace is not None and p.trace is not None
        for col in a.trace:
            np.testing.assert_array_equal(a.trace[col], p.trace[col])
    # Called once, when a map's runs were done and a worker had nothing left (both maps'
    # when they finished together).
    assert len(tails) == 1
    maps = {(o.task.behaviour, o.task.index) for o in tails[0]}
    assert len(tails[0]) == 2 * len(maps) and len(maps) in (1, 2)

    # The sample's figures drawn in the background are those write_outputs draws itself.
    figures = SampleFigures(c, tmp_path / "a")
    assert figures.join() is None
    figures.start(pool.outcomes)
    summary = summarise(pool, version="test")
    early = write_outputs(pool, tmp_path / "a", summary, sample_figures=figures.join())
    plain = write_outputs(pool, tmp_path / "b", summary)
    assert [p.relative_to(tmp_path / "a") for p in early] == [
        p.relative_to(tmp_path / "b") for p in plain]
    assert {"fig5_probability_map.png", "fig6_trajectory.png"} <= {p.name for p in early}
    assert all(p.stat().st_size > 0 for p in early)


def test_workers_are_forked_only_without_other_threads() -> None:
    release = threading.Event()
    helper = threading.Thread(target=release.wait, args=(10.0,))
    helper.start()
    try:
        assert _start_method() == "spawn"  # a fork would copy the helper's locks
    finally:
        release.set()
        helper.join()
    if sys.platform == "linux" and threading.active_count() == 1:
        assert _start_method() == "fork"


def test_workers_below_one_are_refused() -> None:
    with pytest.raises(ConfigError, match="--workers"):
        run_campaign(_campaign(), workers=0)


# --- the summary ---------------------------------------------------------------------------

def _synthetic(ratios: dict[tuple[str, str, int], float], levels: tuple[str, ...],
               planners: tuple[str, ...] = ("paper",), scenarios: int = 2) -> CampaignResult:
    c = _campaign(behaviours=("random", "traffic_rules"), levels=levels, scenarios=scenarios,
                  planners=planners, scenario=ScenarioSpec(duration=4.0))
    outcomes = tuple(
        RunOutcome(task=t, visibility_ratio=ratios[(t.behaviour, t.level, t.index)],
                   uav_visibility=(0.5, 0.5), plan_step_s=np.full(4, 0.002 * (t.index + 1)),
                   wall_s=0.1)
        for t in c.tasks()
    )
    return CampaignResult(c, outcomes, wall_s=1.5)


RATIOS = {
    ("random", "none", 0): 0.6, ("random", "none", 1): 0.8,
    ("random", "all", 0): 0.7, ("random", "all", 1): 0.9,
    ("traffic_rules", "none", 0): 0.5, ("traffic_rules", "none", 1): 0.5,
    ("traffic_rules", "all", 0): 1.0, ("traffic_rules", "all", 1): 0.5,
}


def test_summary_has_the_issue_s_keys_nested_planner_first() -> None:
    s = summarise(_synthetic(RATIOS, ("none", "all")), version="9.9")
    assert tuple(s) == SUMMARY_KEYS
    assert s["table"]["paper"]["random"] == {"none": pytest.approx(0.7), "all": 0.8}
    assert s["std"]["paper"]["random"]["none"] == pytest.approx(np.std([0.6, 0.8], ddof=1))
    assert s["std"]["paper"]["traffic_rules"]["none"] == 0.0
    # Eq. 55: (0.75 - 0.5) / 0.5 = +50 %.
    assert s["delta_pct"]["paper"]["traffic_rules"] == {"none": 0.0, "all": pytest.approx(50.0)}
    assert s["delta_pct"]["paper"]["random"]["all"] == pytest.approx(100 * 0.1 / 0.7)
    assert (s["runs"], s["scenarios_per_behaviour"], s["steps"], s["seed"]) == (8, 2, 4, 3)
    assert s["sensor_range_m"] == 400.0
    assert s["plan_step_ms_median"] == pytest.approx(3.0)
    assert (s["wall_s"], s["version"]) == (1.5, "9.9")


def test_delta_is_null_without_the_no_information_level() -> None:
    ratios = {(b, "road" if lv == "none" else lv, i): v for (b, lv, i), v in RATIOS.items()}
    s = summarise(_synthetic(ratios, ("road", "all")))
    assert s["delta_pct"]["paper"]["random"] == {"road": None, "all": None}


def test_table_is_printed_in_the_paper_s_layout() -> None:
    text = format_tables(summarise(_synthetic(RATIOS, ("none", "all"))))
    lines = text.splitlines()
    assert "No information" in lines[1] and "All information" in lines[1]
    assert lines[1].index("No information") < lines[1].index("All information")
    row = next(line for line in lines if line.startswith("Target that follows traffic rules"))
    assert row.split()[-6:] == ["0.50", "±", "0.00", "0.75", "±", "0.35"]
    assert any(line.startswith("Average") for line in lines)


def test_one_scenario_per_cell_has_no_standard_deviation(tmp_path: Path) -> None:
    # The sample standard deviation of one value does not exist: null, not 0.0, and the
    # tables print the value without "±".
    result = _synthetic(RATIOS, ("none", "all"), scenarios=1)
    s = summarise(result)
    assert s["std"]["paper"] == {"random": {"none": None, "all": None},
                                 "traffic_rules": {"none": None, "all": None}}
    row = next(line for line in format_tables(s).splitlines()
               if line.startswith("Target that follows traffic rules"))
    assert row.split()[-2:] == ["0.50", "1.00"] and "±" not in row
    write_outputs(result, tmp_path, s, sample_figures=[])
    assert json.loads((tmp_path / "summary.json").read_text())["std"] == s["std"]
    md = (tmp_path / "table2.md").read_text()
    assert "| Target that follows traffic rules (TFTR) | 0.50 | 1.00 |" in md
    assert "±" not in md
    assert (tmp_path / "fig7_visibility.png").stat().st_size > 0


def test_several_planners_sit_side_by_side() -> None:
    s = summarise(_synthetic(RATIOS, ("none", "all")))
    # A second planner's numbers, as another planner mode would produce them.
    s["table"]["other"] = s["table"]["paper"]
    s["std"]["other"] = s["std"]["paper"]
    lines = format_tables(s).splitlines()
    assert "planner paper" in lines[0] and "planner other" in lines[0]
    assert all(line.count("Random behaviour") == 2 for line in lines
               if "Random behaviour" in line)
    md = table_markdown(s)
    assert "## planner `paper`" in md and "## planner `other`" in md


def test_summary_of_a_real_campaign_is_identical_when_run_again() -> None:
    c = _campaign(behaviours=("random", "high_turn_ratio"), levels=("none", "all"),
                  scenario=ScenarioSpec(duration=10.0))
    first = summarise(run_campaign(c, workers=1))
    again = summarise(run_campaign(dataclasses.replace(c), workers=1))
    other = summarise(run_campaign(dataclasses.replace(c, seed=4), workers=1))
    assert first["table"] == again["table"]
    assert first["table"] != other["table"]


def test_the_campaign_drives_the_configured_simulated_target() -> None:
    # scenario.target is the truth the campaign drives; planner.target stays the model.
    slow = TargetDynamics(cruise_speed_range=(6.0, 6.0), stop_probability=0.0)
    speeds = {}
    for name, dyn in (("slow", slow), ("default", TargetDynamics())):
        campaign = _campaign(scenario=ScenarioSpec(duration=60.0, target=dyn),
                             behaviours=("random",), levels=("none",), traces=True)
        (outcome,) = run_campaign(campaign, workers=1).outcomes
        assert outcome.trace is not None
        xy = np.column_stack((outcome.trace["target_x"], outcome.trace["target_y"]))
        speeds[name] = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).max())  # m per 1 s
    assert speeds["slow"] <= 6.0 + 1e-6  # a chord is never longer than the road driven
    assert speeds["default"] > 10.0


def test_observe_sees_every_planning_step_and_changes_nothing() -> None:
    b = BEHAVIOURS.index("random")
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(map_seed(3, b, 0)))
    spec = ScenarioSpec(behaviour="random", duration=15.0)
    config = PlannerConfig().with_level("dynamics")
    seen: list[tuple[int, float]] = []
    watched = run_scenario(city, config, spec, np.random.SeedSequence([3, b, 0]),
                           observe=lambda k, plan: seen.append((k, plan.t)))
    plain = run_scenario(city, config, spec, np.random.SeedSequence([3, b, 0]))
    assert seen == [(k, float(k)) for k in range(15)]
    assert np.array_equal(watched.visible, plain.visible)


def test_a_campaign_refuses_a_planner_model_its_target_contradicts() -> None:
    slow_model = PlannerConfig().replace(target=TargetParams(v1=18.0, v2=14.0, v_max=20.0))
    with pytest.raises(ConfigError, match="scenario.target.v_max: 25 exceeds planner.target"):
        _campaign(config=slow_model)
    fits = TargetDynamics(v1=18.0, v2=14.0, v_max=20.0, cruise_speed_range=(5.0, 20.0),
                          fast_cruise_speed_range=(19.0, 20.0))
    assert _campaign(config=slow_model, scenario=ScenarioSpec(target=fits)).scenario.target == fits
