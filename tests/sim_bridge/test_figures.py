"""The PNG figures as a reader sees them: nothing cut at the image's edge, UAVs named by
their MAVLink system ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.image import imread

from planner.manhattan import ManhattanSpec, generate_manhattan
from sim_bridge.closed_loop import trace_columns
from sim_bridge.figures import plot_trajectory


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
