"""A disk cache of the visibility shadow-table rows (docs/performance.md), per map and altitude.

A row depends only on the map, R_C, the bin count, the table's altitude and the cell
(planner.visibility.ShadowRows), so rows filled by one run serve every later run, process and
campaign on the same map. One file per (map ``content_hash``, table altitude, R_C, bins,
construction version), a compressed ``.npz`` whose members carry zip CRCs. Writes go to a temporary
file in the same directory, renamed over the target: a reader sees the old file or the new
one, never a half-written one. A file that cannot be read, fails its CRC or does not match
its key is ignored with a log line; the rows are then computed as without a cache.

The directory is ``$PERSENSE_CACHE`` if set, else ``$XDG_CACHE_HOME/persense``, else
``~/.cache/persense``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import weakref
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from planner.visibility import ShadowRows, VisibilityModel

__all__ = ["CACHE_FORMAT", "VisibilityCache", "default_cache_dir"]

log = logging.getLogger(__name__)

# The file layout's version; the planner's construction version is part of every key too.
CACHE_FORMAT = 1


def default_cache_dir() -> Path:
    """``$PERSENSE_CACHE``, else ``$XDG_CACHE_HOME/persense``, else ``~/.cache/persense``."""
    env = os.environ.get("PERSENSE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "persense"


class VisibilityCache:
    """Shadow-table rows on disk under ``directory`` (created on first write).

    Args:
        directory: where the files live; several processes may share it.
    """

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        # What each model had on disk, per table altitude: save() writes only what grew.
        self._known: weakref.WeakKeyDictionary[VisibilityModel, dict[float, int]] = (
            weakref.WeakKeyDictionary()
        )

    @staticmethod
    def key(model: VisibilityModel, altitude: float) -> dict[str, object]:
        """The key of the rows of ``model``'s table at ``altitude`` (JSON-serialisable)."""
        version, bins, sensor_range = model.shadow_table_key
        return {
            "format": CACHE_FORMAT, "table_version": version, "map": model.city.content_hash,
            "altitude": float(altitude), "sensor_range": sensor_range, "bins": bins,
            "cells": model.city.cells.n_cells,
        }

    def path(self, model: VisibilityModel, altitude: float) -> Path:
        """The file holding the rows of ``model``'s table at ``altitude``."""
        text = json.dumps(self.key(model, altitude), sort_keys=True)
        digest = hashlib.sha256(text.encode()).hexdigest()[:32]
        return self.directory / f"shadow-{digest}.npz"

    def load(self, model: VisibilityModel, altitudes: Iterable[float]) -> int:
        """Add the cached rows of each table altitude to ``model``.

        Args:
            model: the map's visibility model, before or after some use.
            altitudes: the flight altitudes, m; each one's table is built at exactly that
                altitude, so pass them before the model meets UAVs at other altitudes nearby.

        Returns:
            The number of rows added (0 on a cold cache).
        """
        added = 0
        if model.shadow_bins == 0:
            return 0
        for z in sorted({float(a) for a in altitudes}):
            rows = self._read(model, z)
            if rows is None:
                continue
            try:
                added += model.add_shadow_rows(rows)
            except ValueError as exc:  # a table near z built at another altitude
                log.warning("visibility cache: not using %s: %s", self.path(model, z), exc)
                continue
            self._known.setdefault(model, {})[z] = len(rows.cells)
        return added

    def save(self, model: VisibilityModel, *, min_growth: float = 0.0) -> int:
        """Write every table of ``model`` that has rows the cache does not, merged with what
        the file holds now (another process may have added rows since :meth:`load`).

        Args:
            model: the visibility model whose rows to keep.
            min_growth: write a table only when its rows outnumber those last loaded or
                written by more than this fraction (0: any new row), to skip rewriting a
                large file for a few rows.

        Returns:
            The number of files written. An unwritable directory is logged, not raised.
        """
        written = 0
        known = self._known.setdefault(model, {})
        for rows in model.shadow_rows():
            z = rows.altitude
            if len(rows.cells) <= known.get(z, 0) * (1.0 + min_growth):
                continue
            merged = rows
            on_disk = self._read(model, z)
            if on_disk is not None:
                merged = _union(rows, on_disk)
            try:
                self._write(model, merged)
            except OSError as exc:
                log.warning("visibility cache: cannot write to %s: %s", self.directory, exc)
                return written
            known[z] = len(merged.cells)
            written += 1
        return written

    def _read(self, model: VisibilityModel, altitude: float) -> ShadowRows | None:
        path = self.path(model, altitude)
        try:
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
                key = json.loads(str(f["key"][()]))
                rows = ShadowRows(
                    altitude=float(f["altitude"][()]), cells=f["cells"], lo=f["lo"],
                    hi=f["hi"], exact_only=f["exact_only"],
                )
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            log.warning("visibility cache: ignoring unreadable %s: %s", path, exc)
            return None
        if key != self.key(model, altitude) or rows.altitude != float(altitude):
            log.warning("visibility cache: ignoring %s: its key does not match", path)
            return None
        try:
            rows.check(n_cells=model.city.cells.n_cells, n_bins=model.shadow_bins)
        except ValueError as exc:
            log.warning("visibility cache: ignoring %s: %s", path, exc)
            return None
        return rows

    def _write(self, model: VisibilityModel, rows: ShadowRows) -> None:
        path = self.path(model, rows.altitude)
        self.directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp", dir=self.directory)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(
                    f, key=np.array(json.dumps(self.key(model, rows.altitude), sort_keys=True)),
                    altitude=np.array(rows.altitude), cells=rows.cells, lo=rows.lo, hi=rows.hi,
                    exact_only=rows.exact_only,
                )
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def _union(a: ShadowRows, b: ShadowRows) -> ShadowRows:
    """The rows of ``a`` and those of ``b`` for cells ``a`` lacks, cells ascending."""
    extra = ~np.isin(b.cells, a.cells)
    cells = np.concatenate([a.cells, b.cells[extra]])
    order = np.argsort(cells, kind="stable")
    return ShadowRows(
        altitude=a.altitude, cells=cells[order],
        lo=np.concatenate([a.lo, b.lo[extra]])[order],
        hi=np.concatenate([a.hi, b.hi[extra]])[order],
        exact_only=np.concatenate([a.exact_only, b.exact_only[extra]])[order],
    )
