"""Writes the hand-made test maps of this folder (run it from anywhere; the JSON is committed).

Each map is laid out by hand below, coordinate by coordinate where it matters, to hold one
kind of road network a grid does not:

- ``irregular.json``: a street grid drawn askew (every junction moved off the lattice by
  hand), blocks of four to six sides, streets of 8 to 24 m, buildings of 9 to 85 m, two
  missing streets that leave T-junctions (degree 3);
- ``diagonal.json``: a grid crossed by a 45° avenue from the south-west corner to the centre,
  which makes the corner a junction of degree 3, the junctions it passes degree 6 and its end
  at the centre degree 5, with triangular buildings beside it;
- ``curved.json``: a grid with a curved street (a polyline arc of a circle) closing its
  eastern side and an S-bend across its north, meeting the grid at T-junctions.

The maps are checked by the loader (``persense`` refuses an invalid map with a message that
names the element) and used by tests/planner/test_road_model.py and
tests/sim_bridge/test_road_model_flight.py.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent


def _doc(nodes: dict[int, tuple[float, float]], segments: list[dict[str, Any]],
         buildings: list[dict[str, Any]], *, lat: float, lon: float) -> dict[str, Any]:
    return {
        "format": "persense-map", "version": 2,
        "origin": {"lat": lat, "lon": lon, "alt": 0.0},
        "cell_size": 10.0,
        "buildings": buildings,
        "roads": {
            "intersections": [{"id": i, "x": x, "y": y} for i, (x, y) in sorted(nodes.items())],
            "segments": segments,
        },
    }


def _shrunk(corners: list[tuple[float, float]], scale: float) -> list[list[float]]:
    """The block's polygon scaled about its centroid: a building clear of the streets."""
    cx = sum(x for x, _ in corners) / len(corners)
    cy = sum(y for _, y in corners) / len(corners)
    return [[round(cx + scale * (x - cx), 2), round(cy + scale * (y - cy), 2)]
            for x, y in corners]


def irregular() -> dict[str, Any]:
    # 8 x 7 junctions on a ~110 m pitch, each moved by hand (dx, dy) off the lattice.
    jitter = {
        (1, 0): (6, -4), (2, 0): (-9, 3), (3, 0): (12, 0), (5, 0): (-7, 5), (6, 0): (4, -6),
        (0, 1): (3, 8), (1, 1): (-12, 6), (2, 1): (10, -9), (3, 1): (-5, 12), (4, 1): (14, 4),
        (5, 1): (-10, -8), (6, 1): (7, 11), (7, 1): (-4, 3), (0, 2): (-6, -5), (1, 2): (9, 13),
        (2, 2): (-14, -7), (3, 2): (6, 9), (4, 2): (-8, -12), (5, 2): (13, 6), (6, 2): (-9, 10),
        (1, 3): (-7, -11), (2, 3): (12, 8), (3, 3): (-10, 5), (4, 3): (8, -9), (5, 3): (-12, 12),
        (6, 3): (10, -6), (7, 3): (5, -8), (0, 4): (7, 6), (1, 4): (11, -6), (2, 4): (-8, 12),
        (3, 4): (13, -10), (4, 4): (-11, 7), (5, 4): (9, -13), (6, 4): (-6, 9), (1, 5): (-9, 10),
        (2, 5): (7, -12), (3, 5): (-13, 6), (4, 5): (10, 11), (5, 5): (-5, -9), (6, 5): (12, 7),
        (7, 5): (-8, 4), (2, 6): (9, -5), (4, 6): (-10, 6), (6, 6): (6, -7),
    }
    nx, ny, pitch = 8, 7, 110.0
    nodes = {}
    for j in range(ny):
        for i in range(nx):
            dx, dy = jitter.get((i, j), (0, 0))
            nodes[j * nx + i] = (i * pitch + dx, j * pitch + dy)
    # Street widths by row and column (mixed): avenues 24 m, streets 8 to 16 m.
    col_width = [12.0, 16.0, 8.0, 24.0, 10.0, 14.0, 8.0, 12.0]
    row_width = [10.0, 14.0, 8.0, 20.0, 12.0, 8.0, 16.0]
    missing = {("h", 2, 3), ("v", 5, 4)}  # two streets never built: T-junctions at their ends
    oneway = {("h", 1, 1), ("h", 2, 1), ("v", 3, 2), ("v", 3, 3), ("h", 4, 5)}
    segments: list[dict[str, Any]] = []
    for j in range(ny):
        for i in range(nx - 1):
            if ("h", i, j) in missing:
                continue
            segments.append({"id": len(segments), "from": j * nx + i, "to": j * nx + i + 1,
                             "width": row_width[j], "oneway": ("h", i, j) in oneway})
    for j in range(ny - 1):
        for i in range(nx):
            if ("v", i, j) in missing:
                continue
            # One-way streets alternate north and south so that the graph stays connected.
            up = i % 2 == 0
            a, b = (j * nx + i, (j + 1) * nx + i) if up else ((j + 1) * nx + i, j * nx + i)
            segments.append({"id": len(segments), "from": a, "to": b, "width": col_width[i],
                             "oneway": ("v", i, j) in oneway})
    heights = [9, 24, 55, 12, 85, 30, 18, 42, 66, 15, 27, 38]
    buildings = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            if (i + 2 * j) % 5 == 3:  # empty lots
                continue
            c = [nodes[j * nx + i], nodes[j * nx + i + 1], nodes[(j + 1) * nx + i + 1],
                 nodes[(j + 1) * nx + i]]
            if (i, j) in ((2, 2), (2, 3)):  # the lots beside the missing street: one block
                continue
            fp = _shrunk(c, 0.58)
            if (i + j) % 3 == 0:  # a notch: a pentagon (an L-shaped block is six sides)
                (x0, y0), (x1, y1) = fp[0], fp[1]
                fp.insert(1, [round((x0 + x1) / 2, 2), round((y0 + y1) / 2 + 6.0, 2)])
            buildings.append({"footprint": fp, "height": float(heights[(i * 7 + j) % 12])})
    # The block left by the missing street h(2, 3): an L-shaped building of six sides.
    ax = max(nodes[j * nx + 2][0] for j in (2, 3, 4)) + 25.0
    bx = min(nodes[j * nx + 3][0] for j in (2, 3, 4)) - 25.0
    ay = max(nodes[2 * nx + i][1] for i in (2, 3)) + 25.0
    by = min(nodes[4 * nx + i][1] for i in (2, 3)) - 25.0
    buildings.append({"footprint": [[ax, ay], [bx, ay], [bx, by], [(ax + bx) / 2, by],
                                    [(ax + bx) / 2, (ay + by) / 2], [ax, (ay + by) / 2]],
                      "height": 48.0})
    return _doc(nodes, segments, buildings, lat=48.8566, lon=2.3522)


def diagonal() -> dict[str, Any]:
    # 9 x 9 junctions on a 100 m pitch; an avenue at 45° from the corner (0, 0) to the
    # centre (400, 400) through the junctions (100, 100), (200, 200), (300, 300).
    n, pitch = 9, 100.0
    nodes = {j * n + i: (i * pitch, j * pitch) for j in range(n) for i in range(n)}
    segments: list[dict[str, Any]] = []
    for j in range(n):
        for i in range(n - 1):
            segments.append({"id": len(segments), "from": j * n + i, "to": j * n + i + 1,
                             "width": 16.0 if j % 4 == 0 else 12.0,
                             "oneway": j in (2, 6) and i % 2 == 0})
    for j in range(n - 1):
        for i in range(n):
            segments.append({"id": len(segments), "from": j * n + i, "to": (j + 1) * n + i,
                             "width": 16.0 if i % 4 == 0 else 12.0,
                             "oneway": i in (3, 5) and j % 2 == 1})
    for k in range(4):
        segments.append({"id": len(segments), "from": k * n + k, "to": (k + 1) * n + k + 1,
                         "width": 14.0, "oneway": False})
    buildings = []
    heights = [20.0, 35.0, 50.0, 65.0, 40.0, 28.0]
    for j in range(n - 1):
        for i in range(n - 1):
            x0, y0 = i * pitch, j * pitch
            h = heights[(3 * i + j) % 6]
            if i == j and i < 4:  # cut by the avenue: a triangle on each side
                buildings.append({"footprint": [[x0 + 32, y0 + 12], [x0 + 88, y0 + 12],
                                                [x0 + 88, y0 + 68]], "height": h})
                buildings.append({"footprint": [[x0 + 12, y0 + 32], [x0 + 68, y0 + 88],
                                                [x0 + 12, y0 + 88]], "height": h + 10.0})
            elif (i * 5 + j * 3) % 7 != 2:
                buildings.append({"footprint": [[x0 + 15, y0 + 15], [x0 + 85, y0 + 15],
                                                [x0 + 85, y0 + 85], [x0 + 15, y0 + 85]],
                                  "height": h})
    return _doc(nodes, segments, buildings, lat=40.4168, lon=-3.7038)


def curved() -> dict[str, Any]:
    # A 7 x 7 grid on a 100 m pitch, x, y in [0, 600]; its east side is not a straight street
    # but an arc of a circle through (600, 0) and (600, 600) that bulges 120 m east, joined by
    # the grid's rows at T-junctions on the arc; and a street across the north, from (0, 600)
    # to (300, 600), is an S-bend.
    n, pitch = 7, 100.0
    nodes: dict[int, tuple[float, float]] = {}
    for j in range(n):
        for i in range(n - 1):
            nodes[j * n + i] = (i * pitch, j * pitch)
    # The arc: centre (c, 300), radius r, through (600, 0) and (600, 600), apex at x = 720.
    sagitta, half = 120.0, 300.0
    r = (half * half + sagitta * sagitta) / (2.0 * sagitta)
    cx = 720.0 - r

    def arc(y: float) -> tuple[float, float]:
        return (round(cx + math.sqrt(r * r - (y - 300.0) ** 2), 3), y)

    for j in range(n):
        nodes[j * n + n - 1] = arc(j * pitch)
    segments: list[dict[str, Any]] = []
    for j in range(n):
        for i in range(n - 1):
            seg: dict[str, Any] = {"id": len(segments), "from": j * n + i,
                                   "to": j * n + i + 1, "width": 12.0, "oneway": False}
            if j == n - 1 and i < 3:
                # S-bend: the street swings 30 m south and back over three blocks.
                x0 = i * pitch
                sway = [-30.0 * math.sin(math.pi * (x0 + t) / 300.0) for t in (25, 50, 75)]
                seg["points"] = [[x0 + t, round(600.0 + s, 3)]
                                 for t, s in zip((25, 50, 75), sway, strict=True)]
            segments.append(seg)
    for j in range(n - 1):
        for i in range(n):
            seg = {"id": len(segments), "from": j * n + i, "to": (j + 1) * n + i,
                   "width": 18.0 if i == n - 1 else 12.0, "oneway": i == 2 and j % 2 == 0}
            if i == n - 1:  # the arc between two rows, ten vertices in between
                y0 = j * pitch
                seg["points"] = [list(arc(y0 + pitch * t / 11.0)) for t in range(1, 11)]
            segments.append(seg)
    buildings = []
    heights = [22.0, 45.0, 30.0, 60.0, 15.0]
    for j in range(n - 1):
        for i in range(n - 2):
            x0, y0 = i * pitch, j * pitch
            top = y0 + 85.0
            if j == n - 2 and i < 3:
                top = y0 + 45.0  # clear of the S-bend
            if (i + 2 * j) % 6 == 4:
                continue
            buildings.append({"footprint": [[x0 + 15, y0 + 15], [x0 + 85, y0 + 15],
                                            [x0 + 85, top], [x0 + 15, top]],
                              "height": heights[(i + j) % 5]})
    # The blocks between the last grid column (x = 500) and the arc: shaped to the curve.
    for j in range(n - 1):
        y0, y1 = j * pitch + 20.0, (j + 1) * pitch - 20.0
        xa, xb = arc(y0)[0] - 25.0, arc(y1)[0] - 25.0
        xm = arc((y0 + y1) / 2.0)[0] - 25.0
        buildings.append({"footprint": [[520.0, y0], [round(xa, 2), y0],
                                        [round(xm, 2), (y0 + y1) / 2.0], [round(xb, 2), y1],
                                        [520.0, y1]], "height": 35.0})
    return _doc(nodes, segments, buildings, lat=60.1699, lon=24.9384)


def main() -> None:
    for name, build in (("irregular", irregular), ("diagonal", diagonal), ("curved", curved)):
        path = HERE / f"{name}.json"
        path.write_text(json.dumps(build(), indent=1) + "\n", encoding="utf-8")
        print(path)


if __name__ == "__main__":
    main()
