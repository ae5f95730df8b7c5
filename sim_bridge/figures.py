"""The campaign's PNG figures: analogues of the paper's Fig. 5, 6 and 7.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas, never
through pyplot: no display, no global figure state, safe in any process.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import patheffects
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from numpy.typing import NDArray

from planner.citymap import CityMap
from planner.prediction import ProbabilityMap

__all__ = ["plot_probability_map", "plot_trajectory", "plot_visibility_bars"]

_LEVEL_NAMES = {"none": "no information", "dynamics": "dynamic", "road": "road",
                "all": "all information"}
_LEVEL_COLOURS = {"none": "#9e9e9e", "dynamics": "#4c72b0", "road": "#dd8452",
                  "all": "#55a868"}
_BEHAVIOUR_SHORT = {"random": "Random", "traffic_rules": "TFTR", "shortest_path": "SPT",
                    "high_turn_ratio": "HTRT", "decelerating": "DT"}
_UAV_COLOURS = ("#1f77b4", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    # "tight" grows the saved area to every artist: a legend beside the axes and the axis
    # labels are never cut at the image's edge.
    fig.savefig(path, dpi=120, bbox_inches="tight", pad_inches=0.1)


def _uav_label(i: int) -> str:
    """UAV i of a trace (column ``uav{i}_*``) by its MAVLink system id, i + 1, the number
    the daemon's log and status give it."""
    return f"UAV {i + 1}"


def plot_visibility_bars(summary: dict[str, Any], path: Path) -> None:
    """Fig. 7: per behaviour, one bar per level (mean ± std), Eq. 55's Δ written on each.

    Args:
        summary: the campaign summary (``table``, ``std``, ``delta_pct``).
        path: the PNG to write.
    """
    planners = list(summary["table"])
    fig = Figure(figsize=(10.0, 4.2 * len(planners)), layout="constrained")
    for k, p in enumerate(planners):
        ax = fig.add_subplot(len(planners), 1, k + 1)
        behaviours = list(summary["table"][p])
        levels = [lv for lv in _LEVEL_NAMES if lv in summary["table"][p][behaviours[0]]]
        width = 0.8 / len(levels)
        x = np.arange(len(behaviours))
        for j, lv in enumerate(levels):
            means = [summary["table"][p][b][lv] for b in behaviours]
            # One scenario per cell has no standard deviation (null): no error bar.
            sds = [summary["std"][p][b][lv] for b in behaviours]
            yerr = None if any(sd is None for sd in sds) else sds
            xs = x + (j - (len(levels) - 1) / 2) * width
            ax.bar(xs, means, width, yerr=yerr, capsize=2, color=_LEVEL_COLOURS[lv],
                   label=_LEVEL_NAMES[lv])
            for xi, b, m in zip(xs, behaviours, means, strict=True):
                d = summary["delta_pct"][p][b][lv]
                if lv != "none" and d is not None:
                    ax.text(xi, m / 2, f"{d:+.0f}%", ha="center", va="center", rotation=90,
                            fontsize=8, color="white")
        ax.set_xticks(x, [_BEHAVIOUR_SHORT[b] for b in behaviours])
        ax.set_ylim(0.0, 1.05)
        ax.set_ylabel("visibility ratio")
        ax.set_title(f"planner {p}: {summary['scenarios_per_behaviour']} scenarios per "
                     f"behaviour, {summary['steps']} steps; Δ vs no information (Eq. 55)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    _save(fig, path)


def _draw_city(ax: Axes, city: CityMap) -> None:
    roads = city.roads
    if len(roads.segments):
        lines = [roads.seg_polyline(k) for k in range(len(roads.segments))]
        ax.add_collection(LineCollection(lines, colors="#e6e6e6",
                                         linewidths=2.0, zorder=0))
        oneway = roads.seg_oneway
        if oneway.any():
            # An arrow on the middle piece of each one-way polyline, pointing from -> to.
            mids = [(line[(len(line) - 1) // 2], line[(len(line) - 1) // 2 + 1])
                    for line, one in zip(lines, oneway, strict=True) if one]
            ends = np.array(mids)
            mid = ends.mean(axis=1)
            d = ends[:, 1] - ends[:, 0]
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            ax.quiver(mid[:, 0], mid[:, 1], d[:, 0], d[:, 1], color="#b0b0b0", width=0.002,
                      scale=60, zorder=1)
    ax.add_collection(PolyCollection([b.footprint for b in city.buildings],
                                     facecolors="#8a8a8a", edgecolors="#5a5a5a",
                                     linewidths=0.5, zorder=2))
    x0, y0, x1, y1 = city.extent
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x east, m")
    ax.set_ylabel("y north, m")


def _runs(flags: NDArray[np.bool_]) -> list[tuple[int, int, bool]]:
    """Maximal stretches [start, end) of equal flags."""
    out = []
    start = 0
    for k in range(1, len(flags) + 1):
        if k == len(flags) or flags[k] != flags[start]:
            out.append((start, k, bool(flags[start])))
            start = k
    return out


def plot_trajectory(
    city: CityMap, trace: dict[str, NDArray[np.float64]], n_uavs: int, path: Path, *,
    title: str,
) -> Figure:
    """Fig. 6: buildings, roads, the target's path (seen / lost stretches) and the UAVs' paths.

    The UAVs are named by their MAVLink system ids (``uav0`` is UAV 1) and the legend sits
    below the map.

    Args:
        city: the map the run drove on.
        trace: the run's trace columns (closed_loop.trace_columns).
        n_uavs: UAVs in the trace.
        path: the PNG to write.
        title: the figure's title.

    Returns:
        The figure written.
    """
    fig = Figure(figsize=(8.0, 8.0), layout="constrained")
    ax = fig.add_subplot()
    _draw_city(ax, city)
    for i in range(n_uavs):
        ax.plot(trace[f"uav{i}_x"], trace[f"uav{i}_y"], lw=0.8,
                color=_UAV_COLOURS[i % len(_UAV_COLOURS)], label=_uav_label(i), zorder=3)
        ax.plot(trace[f"uav{i}_x"][0], trace[f"uav{i}_y"][0], "o", ms=4,
                color=_UAV_COLOURS[i % len(_UAV_COLOURS)], zorder=3)
    tx, ty = trace["target_x"], trace["target_y"]
    seen = trace["visible"] > 0.5
    labelled = {True: False, False: False}
    for a, b, flag in _runs(seen):
        # Each stretch runs to the next sample so that the path has no gaps.
        sl = slice(a, min(b + 1, len(tx)))
        label = None if labelled[flag] else ("target seen" if flag else "target lost")
        labelled[flag] = True
        ax.plot(tx[sl], ty[sl], lw=2.5, color="#2ca02c" if flag else "#d62728",
                label=label, zorder=4)
    ax.plot(tx[0], ty[0], "k^", ms=7, label="target start", zorder=5)
    # The UAVs orbit beyond the city's edge at times: keep their whole paths in view.
    x0, y0, x1, y1 = city.extent
    xs = np.concatenate([[x0, x1], *(trace[f"uav{i}_x"] for i in range(n_uavs))])
    ys = np.concatenate([[y0, y1], *(trace[f"uav{i}_y"] for i in range(n_uavs))])
    ax.set_xlim(xs.min() - 20.0, xs.max() + 20.0)
    ax.set_ylim(ys.min() - 20.0, ys.max() + 20.0)
    ax.set_title(title, fontsize=10)
    # Below the map, in rows of up to six entries: the map keeps the figure's full width.
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 6),
               fontsize=8)
    _save(fig, path)
    return fig


def plot_probability_map(
    city: CityMap, snapshot: ProbabilityMap, trace: dict[str, NDArray[np.float64]],
    step: int, n_uavs: int, path: Path,
) -> Figure:
    """Fig. 5: the probability map P(c, m) of one planning step, summed over the horizon.

    Each horizon step's map sums to 1, so the sum over m = 1..k* divided by k* is the
    expected share of the horizon the target spends in a cell. The target's true positions
    over the same horizon and the UAVs at that instant are drawn on top.

    Args:
        city: the map.
        snapshot: the prediction made at ``step``.
        trace: the run's trace (truth).
        step: the step the prediction was made at.
        n_uavs: UAVs in the trace.
        path: the PNG to write.

    Returns:
        the figure (saved to ``path``).
    """
    cells = city.cells
    grid = np.zeros(cells.nx * cells.ny)
    valid = snapshot.cells >= 0
    np.add.at(grid, snapshot.cells[valid], snapshot.prob[valid])
    grid /= snapshot.horizon
    image = np.ma.masked_equal(grid.reshape(cells.ny, cells.nx), 0.0)
    fig = Figure(figsize=(8.0, 7.0), layout="constrained")
    ax = fig.add_subplot()
    _draw_city(ax, city)
    x0, y0, x1, y1 = city.extent
    im = ax.imshow(image, origin="lower", extent=(x0, x1, y0, y1), cmap="viridis",
                   interpolation="nearest", zorder=3, alpha=0.9)
    fig.colorbar(im, ax=ax, label="P(c, m), mean over the horizon")
    k = min(step, len(trace["t"]) - 1)
    future = slice(k + 1, min(k + 1 + snapshot.horizon, len(trace["t"])))
    # White with a black outline: seen on the dark heat layer and on the white legend alike.
    ax.plot(trace["target_x"][future], trace["target_y"][future], "o-", color="white",
            mec="black", mew=0.7, ms=4, lw=1.2, label="true target, next k* steps", zorder=5,
            path_effects=[patheffects.withStroke(linewidth=2.4, foreground="black")])
    ax.plot(trace["target_x"][k], trace["target_y"][k], "r*", ms=12, label="true target",
            zorder=6)
    for i in range(n_uavs):
        ax.plot(trace[f"uav{i}_x"][k], trace[f"uav{i}_y"][k], "^", ms=9,
                color=_UAV_COLOURS[i % len(_UAV_COLOURS)], label=_uav_label(i), zorder=6)
    # Zoom on the prediction with a margin that keeps the UAVs in view.
    xs = np.concatenate([snapshot.cell_xy[valid][:, 0],
                         [trace[f"uav{i}_x"][k] for i in range(n_uavs)]])
    ys = np.concatenate([snapshot.cell_xy[valid][:, 1],
                         [trace[f"uav{i}_y"][k] for i in range(n_uavs)]])
    pad = 100.0
    ax.set_xlim(xs.min() - pad, xs.max() + pad)
    ax.set_ylim(ys.min() - pad, ys.max() + pad)
    ax.set_title(f"probability map at t = {trace['t'][k]:.0f} s, level {snapshot.level}, "
                 f"k* = {snapshot.horizon}", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    _save(fig, path)
    return fig
