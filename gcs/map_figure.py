"""``persense map show``: a picture of a persense map (format version 1 or 2), to check an
import at a glance: buildings shaded by height with a colour bar, roads at their width,
an arrow on every one-way road, junctions (dead ends marked apart).

Drawn on a :class:`matplotlib.figure.Figure` with the Agg canvas, never through pyplot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner.errors import MapError
from planner.mapformat import attribution_of

__all__ = ["MapDrawing", "drawing_of", "plot_map"]

Float = NDArray[np.float64]


@dataclass(frozen=True)
class MapDrawing:
    """What the figure shows, map frame (x east, y north, m).

    Attributes:
        footprints: one (K, 2) array per building; heights: m, one per building.
        roads: one (P, 2) polyline per segment, from its ``from`` to its ``to`` junction.
        widths: m, one per segment; oneway: one flag per segment.
        junctions: (N, 2); degree: (N,) roads meeting at each.
    """

    footprints: list[Float]
    heights: list[float]
    roads: list[Float]
    widths: list[float]
    oneway: list[bool]
    junctions: Float
    degree: NDArray[np.int64]
    attribution: str = ""


def _pair(value: Any, element: str) -> tuple[float, float]:
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool)
                       and math.isfinite(v) for v in value)):
        raise MapError(element, "must be a pair [x, y] of finite numbers")
    return float(value[0]), float(value[1])


def _items(obj: Any, key: str, element: str) -> list[Any]:
    if not isinstance(obj, dict) or not isinstance(obj.get(key), list):
        raise MapError(f"{element}.{key}" if element else key, "must be a list")
    items: list[Any] = obj[key]
    return items


def drawing_of(data: Any) -> MapDrawing:
    """The parts of a map dict the figure draws, checked as far as drawing needs.

    Raises:
        MapError: naming the element that is missing or malformed.
    """
    if not isinstance(data, dict) or data.get("format") != "persense-map":
        raise MapError("format", "not a persense map (format must be 'persense-map')")
    if data.get("version", 1) not in (1, 2) or isinstance(data.get("version"), bool):
        raise MapError("version", f"unsupported version {data.get('version')!r}")
    footprints, heights = [], []
    for i, b in enumerate(_items(data, "buildings", "")):
        p = f"buildings[{i}]"
        fp = [_pair(v, f"{p}.footprint[{j}]") for j, v in enumerate(_items(b, "footprint", p))]
        h = b.get("height")
        if isinstance(h, bool) or not isinstance(h, int | float) or not math.isfinite(h):
            raise MapError(f"{p}.height", "must be a finite number")
        footprints.append(np.array(fp, dtype=float).reshape(-1, 2))
        heights.append(float(h))
    roads = data.get("roads")
    xy: dict[Any, tuple[float, float]] = {}
    for i, n in enumerate(_items(roads, "intersections", "roads")):
        p = f"roads.intersections[{i}]"
        if not isinstance(n, dict) or "id" not in n:
            raise MapError(p, "must be an object with an id")
        xy[n["id"]] = _pair([n.get("x"), n.get("y")], f"{p}.x/y")
    lines, widths, oneway = [], [], []
    degree = dict.fromkeys(xy, 0)
    for i, s in enumerate(_items(roads, "segments", "roads")):
        p = f"roads.segments[{i}]"
        if not isinstance(s, dict):
            raise MapError(p, "must be an object")
        for end in ("from", "to"):
            if s.get(end) not in xy:
                raise MapError(f"{p}.{end}", f"no intersection has id {s.get(end)!r}")
            degree[s[end]] += 1
        inner = [_pair(v, f"{p}.points[{j}]") for j, v in enumerate(s.get("points", []))]
        lines.append(np.array([xy[s["from"]], *inner, xy[s["to"]]], dtype=float))
        w = s.get("width")
        if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w):
            raise MapError(f"{p}.width", "must be a finite number")
        widths.append(float(w))
        oneway.append(s.get("oneway") is True)
    return MapDrawing(footprints, heights, lines, widths, oneway,
                      np.array(list(xy.values()), dtype=float).reshape(-1, 2),
                      np.array(list(degree.values()), dtype=np.int64),
                      attribution_of(data.get("attribution", "")))


def _arrow_at_middle(line: Float) -> tuple[Float, Float]:
    """The point half-way along ``line`` (P, 2) and the unit direction of travel there."""
    step = np.diff(line, axis=0)
    length = np.hypot(step[:, 0], step[:, 1])
    along = np.concatenate([[0.0], np.cumsum(length)])
    half = along[-1] / 2.0
    k = int(min(np.searchsorted(along, half, side="right") - 1, len(step) - 1))
    t = (half - along[k]) / max(length[k], 1e-12)
    return line[k] + t * step[k], step[k] / max(length[k], 1e-12)


def plot_map(drawing: MapDrawing, path: Path, *, title: str = "") -> None:
    """Write the PNG ``path``: buildings shaded by height (colour bar, m), roads drawn at
    their width, one-way arrows at each one-way road's middle, junctions (white: dead ends).
    """
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    every = [*drawing.footprints, *drawing.roads]
    pts = np.concatenate(every) if every else np.zeros((1, 2))
    lo, hi = pts.min(axis=0) - 20.0, pts.max(axis=0) + 20.0
    span = np.maximum(hi - lo, 1.0)
    width_in = 10.0
    height_in = float(np.clip(width_in * span[1] / span[0], 4.0, 16.0))
    fig = Figure(figsize=(width_in + 1.5, height_in), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    ax.set_facecolor("#f4f1ea")
    # Points per metre at this scale: a road of width w m is drawn w m wide.
    pt_per_m = min(width_in / span[0], height_in / span[1]) * 72.0
    cmap = colormaps["viridis"]
    norm = Normalize(vmin=0.0, vmax=max(drawing.heights, default=1.0))
    if drawing.footprints:
        ax.add_collection(PolyCollection(drawing.footprints, facecolors=cmap(
            norm(np.asarray(drawing.heights))), edgecolors="#333333", linewidths=0.2,
            zorder=2))
    ax.add_collection(LineCollection(drawing.roads, colors="#9a9a9a",
                                     linewidths=np.asarray(drawing.widths) * pt_per_m,
                                     capstyle="round", joinstyle="round", zorder=1))
    ax.add_collection(LineCollection(drawing.roads, colors="#555555", linewidths=0.4,
                                     zorder=3))
    for line, one in zip(drawing.roads, drawing.oneway, strict=True):
        if one:
            mid, u = _arrow_at_middle(line)
            ax.annotate("", xy=tuple(mid + 6.0 * u), xytext=tuple(mid - 6.0 * u),
                        arrowprops={"arrowstyle": "-|>", "color": "#c0392b", "lw": 0.8,
                                    "mutation_scale": 7}, zorder=5)
    if len(drawing.junctions):
        dead = drawing.degree == 1
        xy = drawing.junctions
        ax.scatter(xy[~dead, 0], xy[~dead, 1], s=6, c="#1f3a93", zorder=4, label="junction")
        ax.scatter(xy[dead, 0], xy[dead, 1], s=10, c="white", edgecolors="#1f3a93",
                   linewidths=0.6, zorder=4, label="dead end")
    ax.plot([], [], color="#c0392b", marker=">", lw=0.8, label="one-way (direction)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 0.12), fontsize=8, frameon=False)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east, m")
    ax.set_ylabel("y north, m")
    ax.set_title(title or (f"{len(drawing.footprints)} buildings, {len(drawing.roads)} road "
                           f"segments ({sum(drawing.oneway)} one-way), "
                           f"{len(drawing.junctions)} junctions"))
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.6,
                 label="building height, m")
    if drawing.attribution:  # the data's licence asks for it wherever the map is shown
        ax.text(0.995, 0.005, drawing.attribution, transform=ax.transAxes, ha="right",
                va="bottom", fontsize=7, color="#333333",
                bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1.5})
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120)
