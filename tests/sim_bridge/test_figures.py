"""The PNG figures as a reader sees them: nothing cut at the image's edge, UAVs named by
their MAVLink system ids."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import to_rgba
from matplotlib.image import imread

from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.prediction import ProbabilityMap
from sim_bridge.closed_loop import trace_columns
from sim_bridge.figures import plot_probability_map, plot_trajectory


def _trace(n_uavs: int, steps: int = 40) -> dict[str, np.ndarray]:
    t = np.arange(steps, dtype=float)
    trace = {c: np.zeros(steps) for c in trace_columns(n_uavs)}
    trace["t"] = t
    trace["target_x"], trace["target_y"] = 10.0 * t, np.zeros(steps)
    for i in range(n_uavs):
        # Beyond the city's south edge, as orbiting UAVs fly: a map a little taller than wide,
        # which fills the figure's width (where a legend beside it was cut off).
        trace[f"uav{i}_x"] = 100.0 + 40.0 * i + 5.0 * t
        trace[f"uav{i}_y"] = -90.0 + 2.0 * t
    trace["visible"] = (t % 10 < 5).astype(float)
    return trace


def test_trajectory_names_uavs_by_system_id_and_keeps_everything_in_the_image(
        tmp_path: Path) -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=4), np.random.default_rng(1))
    png = tmp_path / "trajectory.png"
    fig = plot_trajectory(city, _trace(3), 3, png, title="a run")
    labels = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    assert labels == ["UAV 1", "UAV 2", "UAV 3", "target seen", "target lost", "target start"]
    image = imread(png)
    # The saved area holds every artist with a white margin: a legend or an axis label cut
    # at the edge would leave ink in the outermost pixels.
    border = np.concatenate([image[:3].reshape(-1, 4), image[-3:].reshape(-1, 4),
                             image[:, :3].reshape(-1, 4), image[:, -3:].reshape(-1, 4)])
    assert np.all(border[:, :3] > 0.99)


def _colours(handle: Any) -> list[tuple[float, ...]]:
    """Every colour a legend entry is drawn in: line, marker face and edge, outline stroke."""
    colours = [to_rgba(c) for c in (handle.get_color(), handle.get_markerfacecolor(),
                                    handle.get_markeredgecolor())]
    for effect in handle.get_path_effects():
        foreground = getattr(effect, "_gc", {}).get("foreground")
        if foreground is not None:
            colours.append(to_rgba(foreground))
    return colours


def test_every_entry_of_the_probability_map_legend_shows_on_the_legend(
        tmp_path: Path) -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=4), np.random.default_rng(1))
    k, n = 3, 5
    xy = np.tile(np.array([[[50.0, 50.0]]]), (k, n, 1))
    cells = np.tile(city.cells.cell_of(xy[0, :1]), (k, 1))
    snapshot = ProbabilityMap(samples=xy, cells=cells, prob=np.ones((k, 1)),
                              cell_xy=xy[:, :1], level="dynamics")
    fig = plot_probability_map(city, snapshot, _trace(2), 10, 2, tmp_path / "fig5.png")
    (legend,) = [a.get_legend() for a in fig.axes if a.get_legend() is not None]
    background = to_rgba(legend.get_frame().get_facecolor())
    for handle, text in zip(legend.legend_handles, legend.get_texts(), strict=True):
        # An entry drawn only in the legend's own colour is invisible there.
        assert any(max(abs(a - b) for a, b in zip(c[:3], background[:3], strict=True)) > 0.3
                   for c in _colours(handle) if c[3] > 0), text.get_text()
