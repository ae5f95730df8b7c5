"""``persense map``: import a town from OpenStreetMap or GeoJSON (``persense map import``),
and draw a map to check it (``persense map show``); docs/map-import.md.

The importer and matplotlib are imported only by the action that needs them.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

from gcs.commands.arguments import writable_file
from gcs.files import read_regular_text, write_text_atomic
from planner.errors import ConfigError, MapError

__all__ = ["add_parser", "parse_floats", "run_import", "run_show"]


def parse_floats(text: str, *, option: str, count: int) -> tuple[float, ...]:
    """``count`` comma-separated finite numbers (``60.16,24.93``); errors name ``option``."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ConfigError(option, f"{text!r} is not {count} comma-separated numbers")
    return values


def add_parser(sub: Any) -> None:
    from gcs.osm_tags import DEFAULT_HIGHWAYS, HIGHWAY_WIDTHS

    p = sub.add_parser("map", help="import OpenStreetMap or GeoJSON into a persense map; "
                                   "draw a map")
    actions = p.add_subparsers(dest="map_action", required=True, metavar="ACTION")
    imp = actions.add_parser(
        "import", help="OpenStreetMap (.osm, .osm.bz2, .osm.pbf) or GeoJSON to a persense map "
                       "(format version 2)",
        description="Buildings with their heights and the drivable road network of a town, "
                    "clipped to a box, in the persense map format. OpenStreetMap data is "
                    "(c) OpenStreetMap contributors, ODbL: credit it wherever the map is "
                    "shown or published (docs/map-import.md).")
    imp.add_argument("input", help="the .osm, .osm.bz2, .osm.pbf or .geojson file")
    imp.add_argument("--attribution", metavar="TEXT",
                     help="the credit line the map carries and every view of it shows "
                          "(default: OpenStreetMap's for OSM input, none for GeoJSON)")
    imp.add_argument("--out", required=True, metavar="FILE",
                     help="the map JSON to write (whole or not at all)")
    imp.add_argument("--bbox", metavar="S,W,N,E",
                     help="the box to keep, degrees (default: the file's bounds, else its "
                          "data's)")
    imp.add_argument("--origin", metavar="LAT,LON",
                     help="the map frame's origin, degrees (default: the box's centre)")
    imp.add_argument("--highways", metavar="CLASSES",
                     help="comma-separated drivable highway classes to keep, of "
                          f"{', '.join(HIGHWAY_WIDTHS)} (default: all but "
                          f"{', '.join(sorted(HIGHWAY_WIDTHS.keys() - set(DEFAULT_HIGHWAYS)))}"
                          "); a leading + adds to the default (+service)")
    imp.add_argument("--storey-height", type=float, default=3.0, metavar="M",
                     help="height of one building:levels storey, m (default 3)")
    imp.add_argument("--default-height", type=float, default=9.0, metavar="M",
                     help="height of a building with neither height nor building:levels, m "
                          "(default 9)")
    imp.add_argument("--merge-distance", type=float, default=10.0, metavar="M",
                     help="junctions joined by a road this short become one junction, m "
                          "(default 10; 0 merges none)")
    imp.add_argument("--cell-size", type=float, default=10.0, metavar="M",
                     help="the map's cell size, m (default 10, the paper's)")
    imp.add_argument("--min-road-width", type=float, default=3.0, metavar="M",
                     help="a road is narrowed to clear a building down to this width, m; "
                          "below it the building is cut back (default 3)")
    imp.add_argument("--min-building-area", type=float, default=2.0, metavar="M2",
                     help="footprint pieces smaller than this are dropped, m² (default 2)")
    imp.set_defaults(run=run_import)
    show = actions.add_parser("show", help="draw a persense map to a PNG: buildings by "
                                           "height, roads, one-ways, junctions")
    show.add_argument("map", help="a persense map JSON (format version 1 or 2)")
    show.add_argument("--out", required=True, metavar="FILE", help="the PNG to write")
    show.add_argument("--title", help="the figure's title (default: what the map holds)")
    show.set_defaults(run=run_show)


def _options(args: argparse.Namespace) -> Any:
    from gcs.map_import import ImportOptions
    from gcs.osm_tags import DEFAULT_HIGHWAYS

    highways = frozenset(DEFAULT_HIGHWAYS)
    if args.highways is not None:
        text = args.highways.strip()
        named = {c.strip() for c in text.lstrip("+").split(",") if c.strip()}
        highways = highways | named if text.startswith("+") else frozenset(named)
    bbox = origin = None
    if args.bbox:
        s, w, n, e = parse_floats(args.bbox, option="--bbox", count=4)
        bbox = (s, w, n, e)
    if args.origin:
        lat, lon = parse_floats(args.origin, option="--origin", count=2)
        origin = (lat, lon)
    return ImportOptions(
        bbox=bbox, origin=origin, highways=frozenset(highways),
        storey_height=args.storey_height, default_height=args.default_height,
        merge_distance=args.merge_distance, cell_size=args.cell_size,
        min_road_width=args.min_road_width, min_building_area=args.min_building_area,
        attribution=args.attribution)


def run_import(args: argparse.Namespace) -> int:
    from gcs.map_import import import_map

    options = _options(args)
    out = writable_file(args.out, option="--out")
    started = time.perf_counter()
    result = import_map(args.input, options)
    text = json.dumps(result.map, separators=(",", ":"), allow_nan=False)
    try:
        write_text_atomic(out, text + "\n")
    except OSError as exc:
        raise ConfigError("--out", f"cannot write {out}: {exc.strerror or exc}") from None
    for line in result.summary.lines():
        print(line)
    credit = result.map.get("attribution")
    print(f"wrote       {out} ({len(text) / 1e3:.0f} kB) in {time.perf_counter() - started:.1f} "
          f"s{'; credit: ' + credit if credit else ''}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from gcs.map_figure import drawing_of, plot_map

    out = writable_file(args.out, option="--out")
    try:
        text = read_regular_text(args.map)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("map", f"cannot read {args.map}: "
                                 f"{getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise MapError("map", f"{args.map} is not valid JSON: {exc}") from None
    drawing = drawing_of(data)
    tmp = out.with_name(f".{out.name}.tmp.png")
    try:
        plot_map(drawing, tmp, title=args.title or "")
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"wrote {out}: {len(drawing.footprints)} buildings, {len(drawing.roads)} road "
          f"segments, {len(drawing.junctions)} junctions")
    return 0

