"""The real scans of the data folder, their split and registration voxels (``benchmarks/real_scans.json``).

The scans themselves stay outside the repository, in the folder named by the ``PCREG_DATA`` environment
variable (default ``/work/shared/data``, described by its ``README.md``); ``real_scans.json`` lists each
with its path in that folder, sensor kind, unit, registration voxel, licence, whether the package may bundle
it (``vendor``) and its split: ``"train"``, ``"validation"``, ``"test"`` or ``null`` (in none: the LiDAR
pair of the demo).

    >>> from _scans import load_split
    >>> scans = load_split("validation")            # doctest: +SKIP
    >>> points, voxel = scans["hippo2"]               # doctest: +SKIP

``python benchmarks/_scans.py`` prints the table; ``--check`` recomputes every voxel by the rule
(:func:`registration_voxel`) and fails when one differs from the file.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

DATA_ENV = "PCREG_DATA"
DEFAULT_DATA = "/work/shared/data"
SPLIT_FILE = Path(__file__).resolve().with_name("real_scans.json")
SPLITS = ("train", "validation", "test")
TARGET_CELLS = 5000  # registration voxel: the grid edge at which a scan occupies this many cells ...
SPACING_FACTOR = 2.0  # ... but at least this many median nearest-neighbour spacings (ScanPairs' default voxel)
_SPACING_QUERIES = 20000  # points used to estimate the spacing of a large scan (as pcreg.data.ScanPairs)


class Scan(NamedTuple):
    """One loaded scan: (N, 3) float64 points in the scan's own unit, centred, and its registration voxel."""

    points: np.ndarray
    voxel: float


def data_folder() -> Path:
    """The folder of the real scans: ``$PCREG_DATA``, default ``/work/shared/data``; an error when missing."""
    folder = Path(os.environ.get(DATA_ENV, DEFAULT_DATA))
    if not folder.is_dir():
        raise FileNotFoundError(
            f"the real-scan data folder {str(folder)!r} does not exist: set the {DATA_ENV} environment variable "
            f"to the folder holding the scans of real_scans.json (default {DEFAULT_DATA})"
        )
    return folder


@lru_cache(maxsize=None)
def _table(path: str) -> dict:
    return json.loads(Path(path).read_text())


def split_table() -> dict:
    """The parsed ``real_scans.json``: ``{"voxel_rule", "notes", "scans": {name: entry}, ...}``."""
    return _table(str(SPLIT_FILE))


def _check_split(name: str) -> str:
    if name not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {name!r}")
    return name


def scan_names(split: str) -> tuple[str, ...]:
    """Names of the scans of ``split`` (``"train"``, ``"validation"`` or ``"test"``), in file order."""
    _check_split(split)
    return tuple(n for n, e in split_table()["scans"].items() if e["split"] == split)


def scan_voxels(split: str) -> dict[str, float]:
    """``{name: registration voxel}`` of the scans of ``split`` (no data needed)."""
    scans = split_table()["scans"]
    return {n: float(scans[n]["voxel"]) for n in scan_names(split)}


def read_scan(name: str) -> np.ndarray:
    """The scan ``name`` of ``real_scans.json`` as (N, 3) float64 in its own unit, as stored (not centred)."""
    from pcreg.io import read_points

    scans = split_table()["scans"]
    if name not in scans:
        raise KeyError(f"no scan {name!r} in {SPLIT_FILE.name}; known: {sorted(scans)}")
    path = data_folder() / scans[name]["path"]
    if not path.is_file():
        raise FileNotFoundError(
            f"scan {name!r}: {str(path)!r} is missing; {DATA_ENV} must name the folder of data/README.md's scans"
        )
    return np.asarray(read_points(path), dtype=np.float64)


def load_scan(name: str) -> Scan:
    """The scan ``name``: points in its own unit, centred at their bounding-box centre, and its voxel.

    Centring keeps the unit and the shape; it only drops the large map coordinates of the LiDAR tiles
    (UTM or state-plane offsets of 10^5-10^6), which would cost float32 precision in the network.
    """
    pts = read_scan(name)
    pts = np.ascontiguousarray(pts - (pts.min(axis=0) + pts.max(axis=0)) / 2)
    return Scan(pts, float(split_table()["scans"][name]["voxel"]))


def load_split(name: str) -> dict[str, Scan]:
    """``{scan name: Scan(points, voxel)}`` of the split ``name`` (``"train"``, ``"validation"``, ``"test"``).

    Shape:
        each ``points``: (N, 3) float64, in the scan's own unit (see ``real_scans.json``), centred.

    Raises:
        ValueError: an unknown split name.
        FileNotFoundError: the data folder (``$PCREG_DATA``) or one of its scans is missing.
    """
    names = scan_names(name)
    data_folder()
    return {n: load_scan(n) for n in names}


def median_spacing(points: np.ndarray) -> float:
    """Median distance from a point to its nearest other point (estimated on at most 20,000 queries)."""
    from pcreg.ops import knn

    step = max(1, -(-points.shape[0] // _SPACING_QUERIES))
    _, dist = knn(points[::step], points, 2)
    return float(np.median(dist[:, 1]))


def registration_voxel(points: np.ndarray, cells: int = TARGET_CELLS, spacing_factor: float = SPACING_FACTOR) -> float:
    """The voxel rule of ``real_scans.json``, in the points' unit, rounded to 3 significant digits.

    The edge of an axis-aligned grid (anchored at the scan's minimum corner, as
    :func:`pcreg.ops.grid_subsample`) on which the scan's distinct points occupy ``cells`` cells (geometric
    bisection), but at least ``spacing_factor`` median nearest-neighbour spacings, so that resampling at
    that voxel always merges points (scans with fewer distinct points than ``cells`` get that floor).
    """
    from pcreg.ops import grid_subsample

    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    floor = spacing_factor * median_spacing(pts)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))

    def occupied(v: float) -> int:
        return int(grid_subsample(pts, v).points.shape[0])

    lo, hi = diag * 1e-4, diag
    edge = 0.0
    if occupied(lo) >= cells:
        for _ in range(40):  # occupied(lo) >= cells > occupied(hi)
            mid = float(np.sqrt(lo * hi))
            lo, hi = (mid, hi) if occupied(mid) >= cells else (lo, mid)
        edge = hi
    return float(f"{max(edge, floor):.3g}")


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="recompute every voxel by the rule and compare")
    args = ap.parse_args(argv)
    bad = 0
    print("| scan | sensor | unit | voxel | split | vendor |" + (" rule |" if args.check else ""))
    for name, e in split_table()["scans"].items():
        row = f"| {name} | {e['sensor']} | {e['unit']} | {e['voxel']:g} | {e['split'] or '-'} | {e['vendor']} |"
        if args.check:
            v = registration_voxel(read_scan(name))
            bad += v != e["voxel"]
            row += f" {v:g}{'' if v == e['voxel'] else ' DIFFERS'} |"
        print(row)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
