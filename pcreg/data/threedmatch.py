"""3DMatch and 3DLoMatch registration pairs from the published files: :class:`ThreeDMatchPairs`.

Three layouts are read (``layout="auto"`` picks the first one present, in this order):

``"geotransformer"`` (GeoTransformer's ``data/3DMatch``)::

    <root>/metadata/<benchmark>.pkl        list of dicts: scene_name, frag_id0, frag_id1, overlap,
                                           pcd0, pcd1, rotation (3, 3), translation (3,)
    <root>/data/<pcd0 or pcd1>             e.g. data/test/7-scenes-redkitchen/cloud_bin_0.pth

  pcd0 (frag_id0) is the target (GeoTransformer's ref); ``[rotation | translation]`` maps pcd1 into it.

``"predator"`` (OverlapPredator's ``configs/indoor/*.pkl`` with ``data/indoor``)::

    <root>/<benchmark>.pkl or <root>/<benchmark>_info.pkl (or ``benchmark`` = a path to the pickle)
                                           dict of lists / arrays: src, tgt, rot, trans, overlap
    <root>/<src or tgt>                    e.g. test/7-scenes-redkitchen/cloud_bin_0.pth

  ``[rot | trans]`` maps src (the source) into tgt (the target).

``"raw"`` (the benchmark logs with ``.ply`` fragments, as CAST's test set)::

    <root>/<benchmark>/<scene>/gt.log      (also <root>/benchmark/<benchmark>/... or benchmarks/...)
    <root>/<benchmark>/<scene>/gt.info     optional: the 6x6 information matrices (RMSE of the protocol)
    <root>/<benchmark>/<scene>/gt_overlap.log  optional: rows "i j overlap"
    fragments, the first arrangement that holds the scene's clouds:
      <root>/fragments/<scene>/cloud_bin_<i>.ply
      <root>/<scene>/cloud_bin_<i>.ply
      <root>/<scene>/fragments/cloud_bin_<i>.ply
      <root>/test/<scene>/fragments/cloud_bin_<i>.ply   (Predator's raw 3dmatch.zip, CAST)
      <root>/test/<scene>/cloud_bin_<i>.pth             (GeoTransformer's data folder as root)
      <root>/data/test/<scene>/cloud_bin_<i>.pth

  A ``gt.log`` block ``i j n`` + 4x4 maps fragment ``j`` into fragment ``i``: target = ``i``, source = ``j``.

Named pair lists (:data:`THREEDMATCH_PAIR_LISTS`, the ``pair_list`` option) select the test scenes a paper's
code evaluates: ``"cast"`` keeps all 8 scenes of both benchmarks; ``"mtpcr"`` leaves ``7-scenes-redkitchen`` out
of 3DMatch (3DLoMatch keeps all 8). pcreg does not ship the authors' list files: the selection applies to
the files under ``root``.

Clouds are loaded lazily in ``__getitem__``: ``.pth`` files through :func:`pcreg.data._unpickle.load_pth`
(``torch.load(weights_only=True)``, never a plain unpickle), other formats through :func:`pcreg.io.read_points`.
The metadata pickles are read by the restricted :func:`pcreg.data._unpickle.load_pickle`.

Examples:
    >>> import tempfile, pathlib
    >>> import numpy as np
    >>> from pcreg.io import write_points
    >>> from pcreg.data.threedmatch import ThreeDMatchPairs
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> pts = np.random.default_rng(0).uniform(0, 1, (200, 3))
    >>> for k in range(3):
    ...     _ = write_points(root / "fragments" / "kitchen" / f"cloud_bin_{k}.ply", pts + k)
    >>> log = root / "3DMatch" / "kitchen" / "gt.log"; log.parent.mkdir(parents=True)
    >>> eye = "\\n".join(" ".join(str(float(r == c)) for c in range(4)) for r in range(4))
    >>> _ = log.write_text(f"0 1 3\\n{eye}\\n0 2 3\\n{eye}\\n")
    >>> pairs = ThreeDMatchPairs(root, "3DMatch")
    >>> len(pairs), pairs.layout, pairs[1].name, pairs[1].target.shape
    (2, 'raw', 'kitchen:0-2', (200, 3))
    >>> len(ThreeDMatchPairs(root, "3DMatch", non_consecutive=True))   # the RR protocol skips j - i == 1
    1
    >>> len(ThreeDMatchPairs(root, "3DMatch", scenes=["kitchen"]))
    2
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..validation import check_bool, check_option, check_scalar
from ._sequence import PairSequence, _seed_of
from .pair import RegistrationPair

__all__ = ["ThreeDMatchPairs", "THREEDMATCH_LAYOUTS", "ThreeDMatchPairList", "THREEDMATCH_PAIR_LISTS"]

THREEDMATCH_LAYOUTS = ("geotransformer", "predator", "raw")
"""The on-disk layouts :class:`ThreeDMatchPairs` reads (``layout="auto"`` tries them in this order)."""

_BENCHMARK_NAMES = ("3DMatch", "3DLoMatch")


@dataclass(frozen=True)
class ThreeDMatchPairList:
    """A named selection of the 3DMatch / 3DLoMatch test scenes: the scenes one paper's code evaluates.

    Attributes:
        name: the key in :data:`THREEDMATCH_PAIR_LISTS`.
        description: one line for reports.
        excluded_scenes: benchmark name (``"3DMatch"``, ``"3DLoMatch"``) -> the scene names left out; a
            benchmark not in the mapping keeps every scene.
        num_pairs: benchmark name -> (all pairs, non-consecutive pairs) of the published benchmark under
            this list. :class:`ThreeDMatchPairs` warns when the files under its root give another count.

    Examples:
        >>> mtpcr = THREEDMATCH_PAIR_LISTS["mtpcr"]
        >>> mtpcr.keeps("3DMatch", "7-scenes-redkitchen"), mtpcr.keeps("3DLoMatch", "7-scenes-redkitchen")
        (False, True)
        >>> mtpcr.num_pairs["3DMatch"]
        (1117, 830)
    """

    name: str
    description: str = ""
    excluded_scenes: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    num_pairs: Mapping[str, tuple[int, int]] = field(default_factory=dict)

    def keeps(self, benchmark: str, scene: str) -> bool:
        """Whether the list keeps ``scene`` of ``benchmark`` (``"3DMatch"`` or ``"3DLoMatch"``)."""
        return scene not in self.excluded_scenes.get(benchmark, ())


THREEDMATCH_PAIR_LISTS: dict[str, ThreeDMatchPairList] = {
    "cast": ThreeDMatchPairList(
        "cast", "CAST's benchmark list: the 8 test scenes of 3DMatch and of 3DLoMatch",
        excluded_scenes={}, num_pairs={"3DMatch": (1623, 1279), "3DLoMatch": (1781, 1726)},
    ),
    "mtpcr": ThreeDMatchPairList(
        "mtpcr", "MT-PCR's benchmark list: 3DMatch without 7-scenes-redkitchen (7 scenes), 3DLoMatch's 8 scenes",
        excluded_scenes={"3DMatch": ("7-scenes-redkitchen",)},
        num_pairs={"3DMatch": (1117, 830), "3DLoMatch": (1781, 1726)},
    ),
}
"""The named pair lists of :class:`ThreeDMatchPairs` (``pair_list=``), keyed by name.

``"cast"``: CAST's ``data/3dmatch_list/benchmark`` (3DMatch: 8 scenes, 1623 pairs, 1279 non-consecutive;
3DLoMatch: 8 scenes, 1781 pairs, 1726 non-consecutive). ``"mtpcr"``: MT-PCR's, the same without
``7-scenes-redkitchen`` on 3DMatch (7 scenes, 1117 pairs, 830 non-consecutive; 3DLoMatch as CAST).
"""

_FRAGMENT_TEMPLATES = (
    "fragments/{scene}/cloud_bin_{i}.ply",
    "{scene}/cloud_bin_{i}.ply",
    "{scene}/fragments/cloud_bin_{i}.ply",
    "test/{scene}/fragments/cloud_bin_{i}.ply",
    "test/{scene}/cloud_bin_{i}.pth",
    "data/test/{scene}/cloud_bin_{i}.pth",
    "fragments/{scene}/cloud_bin_{i}.pth",
    "{scene}/cloud_bin_{i}.pth",
)
_BENCHMARK_DIRS = ("{b}", "benchmark/{b}", "benchmarks/{b}")
_FRAG_ID = re.compile(r"cloud_bin_(\d+)")


# --------------------------------------------------------------------------------------------------------
# helpers shared by the benchmark readers (kitti.py and eth.py import them)
# --------------------------------------------------------------------------------------------------------


def _check_root(root: Any, what: str, layout_help: str) -> Path:
    if not isinstance(root, (str, os.PathLike)):
        raise TypeError(f"root must be a str or os.PathLike, got {type(root).__name__}")
    p = Path(root)
    if not p.is_dir():
        raise FileNotFoundError(f"root {str(p)!r} is not a directory; expected the {what} folder laid out as\n{layout_help}")
    return p


def _read_cloud(path: Path) -> np.ndarray:
    """(N, 3) float64 points of a fragment file (.pth through the safe loader, others through pcreg.io)."""
    if path.suffix == ".pth":
        from ._unpickle import load_pth

        arr = np.asarray(load_pth(path))
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise ValueError(f"{str(path)!r} holds an array of shape {arr.shape}; expected (N, 3) points")
        return np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    from ..io import read_points

    return read_points(path)


def _prepare(points: np.ndarray, voxel_size: float | None, max_points: int | None, seed: int, index: int, which: int):
    """Voxelize (barycentres), then keep a seeded random subset of ``max_points`` (CAST's order)."""
    if voxel_size is not None:
        from ..ops import grid_subsample

        points = grid_subsample(points, voxel_size).points
    if max_points is not None and points.shape[0] > max_points:
        rng = np.random.default_rng([seed, index, which])
        points = points[np.sort(rng.choice(points.shape[0], max_points, replace=False))]
    return np.ascontiguousarray(points)


def _make_T(R: Any, t: Any, where: str) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{where}: expected a (3, 3) rotation and a (3,) translation, got {R.shape} and {t.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


class _BenchmarkPairs(PairSequence):
    """Common Sequence protocol of the benchmark readers: records in, RegistrationPairs out, lazily."""

    _records: list[dict[str, Any]]

    def _init_sampling(self, voxel_size: Any, max_points: Any, random_state: Any) -> None:
        self.voxel_size = check_scalar(voxel_size, "voxel_size", min=0.0, include_min=False, allow_none=True)
        self.max_points = check_scalar(max_points, "max_points", kind=int, min=1, allow_none=True)
        self.random_state = random_state
        self.seed = _seed_of(random_state)

    def __len__(self) -> int:
        return len(self._records)

    def _make_pair(self, i: int) -> RegistrationPair:
        return self._pair(i, self._records[i])

    @property
    def metadata(self) -> list[dict[str, Any]]:
        """One dict per pair (names, files, ground truth, overlap, ...), without loading any points."""
        return [dict(r) for r in self._records]

    def _load(self, k: int, path: Path, which: int) -> np.ndarray:
        if not path.is_file():
            raise FileNotFoundError(
                f"{'target' if which == 0 else 'source'} cloud {str(path)!r} of pair {k} does not exist; "
                f"expected {type(self).__name__}'s layout:\n{self._layout_help}"
            )
        return _prepare(_read_cloud(path), self.voxel_size, self.max_points, self.seed, k, which)

    def _pair(self, k: int, rec: dict[str, Any]) -> RegistrationPair:
        target = self._load(k, rec["target_file"], 0)
        source = self._load(k, rec["source_file"], 1)
        extras = {key: rec[key] for key in self._extra_keys if key in rec}
        return RegistrationPair(source, target, rec["T_target_source"], name=rec["name"], overlap=rec.get("overlap"),
                                extras=extras)

    _extra_keys: tuple[str, ...] = ()
    _layout_help = ""


class ThreeDMatchPairs(_BenchmarkPairs):
    """3DMatch / 3DLoMatch pairs (test, val or train) read from the published GeoTransformer, Predator or raw files.

    See the module docstring for the three layouts. Each item is a :class:`RegistrationPair` with the target
    (GeoTransformer's ref, Predator's tgt, ``gt.log``'s ``i``) and the source, the ground-truth
    ``T_target_source``, the ``overlap`` (None when the files do not give it) and ``name``
    ``"<scene>:<target id>-<source id>"``. Nothing but the metadata is read at construction; clouds are
    loaded in ``__getitem__``, then optionally voxelized (``voxel_size``, barycentres of
    :func:`pcreg.ops.grid_subsample`) and cut to a seeded random subset of ``max_points`` (CAST keeps
    30000), in that order.

    Args:
        root: the dataset folder (see the layouts).
        benchmark: ``"3DMatch"``, ``"3DLoMatch"``, or a split name (``"train"``, ``"val"``: GeoTransformer's
            ``metadata/<name>.pkl``, Predator's ``<name>_info.pkl``); with ``layout="predator"`` also a path
            to the info pickle.
        layout: ``"auto"`` (the first layout whose files exist, in the order geotransformer, predator, raw),
            or one of :data:`THREEDMATCH_LAYOUTS`.
        voxel_size: voxel edge for subsampling each cloud on load (metres), None for none.
        max_points: keep at most this many points per cloud (a random subset), None for all.
        non_consecutive: drop the pairs of consecutive fragments (``source id - target id == 1``), as the
            registration-recall protocol does (3DMatch: 1279 of 1623 pairs; 3DLoMatch: 1726 of 1781).
        pair_list: None (every scene in the files), or a name of :data:`THREEDMATCH_PAIR_LISTS`: ``"cast"``
            (the 8 test scenes) or ``"mtpcr"`` (3DMatch without ``7-scenes-redkitchen``: 1117 pairs, 830
            non-consecutive). Only for the ``3DMatch`` and ``3DLoMatch`` benchmarks.
        scenes: None (every scene), or the scene names to keep (each must be in the files); combines with
            ``pair_list`` (a scene must pass both).
        random_state: seed of the ``max_points`` subsets: None (fresh entropy fixed at construction), an
            int or a Generator. Pair ``k``'s subsets depend only on ``(random_state, k)``.

    Attributes:
        layout: the layout read.
        scenes: the scene names of the selected pairs, in order of first appearance.
        benchmark_name: ``"3DMatch"`` or ``"3DLoMatch"`` when ``benchmark`` names one of them (also as a
            pickle such as ``3DMatch.pkl`` or ``3DLoMatch_info.pkl``), else None (``"train"``, ``"val"``, ...).
        pair_list: the ``pair_list`` name, or None.
        scene_selection: the ``scenes`` argument as a tuple, or None.
        seed: the integer seed of the subsets.
        metadata: list of dicts, one per pair: ``name, scene, target_id, source_id, target_file, source_file,
            T_target_source, overlap`` (and ``info``, the 6x6 ``gt.info`` matrix, in the raw layout when present).

    Shape:
        Each item: source (N, 3), target (M, 3) float64, ``T_target_source`` (4, 4); ``extras`` holds
        ``scene``, ``target_id``, ``source_id`` (and ``info`` (6, 6) when known).

    Raises:
        FileNotFoundError: missing root, metadata or log files (the message shows the expected layout);
            on access, a missing fragment file.
        ValueError: unknown layout, malformed metadata, a pickle with globals other than plain data
            (:class:`pcreg.exceptions.UnsafePickleError`), bad parameter values, an unknown ``pair_list``,
            ``pair_list`` on a benchmark other than 3DMatch / 3DLoMatch, a scene of ``scenes`` not in the
            files, or a selection that leaves no pair.
        TypeError: wrong argument types.

    Warns:
        UserWarning: with ``pair_list`` (and no ``scenes``), when the files give another number of pairs
            than the published benchmark under that list (an incomplete download, another benchmark).

    Examples:
        >>> import pickle, tempfile, pathlib
        >>> import numpy as np
        >>> import torch
        >>> from pcreg.data.threedmatch import ThreeDMatchPairs
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> (root / "data" / "test" / "kitchen").mkdir(parents=True); (root / "metadata").mkdir()
        >>> pts = np.random.default_rng(0).uniform(0, 1, (300, 3))
        >>> torch.save(pts, root / "data" / "test" / "kitchen" / "cloud_bin_0.pth")
        >>> torch.save(pts - [0.1, 0, 0], root / "data" / "test" / "kitchen" / "cloud_bin_2.pth")
        >>> meta = [dict(scene_name="kitchen", frag_id0=0, frag_id1=2, overlap=0.9, rotation=np.eye(3),
        ...              translation=np.array([0.1, 0, 0]), pcd0="test/kitchen/cloud_bin_0.pth",
        ...              pcd1="test/kitchen/cloud_bin_2.pth")]
        >>> _ = (root / "metadata" / "3DMatch.pkl").write_bytes(pickle.dumps(meta))
        >>> pairs = ThreeDMatchPairs(root, "3DMatch", max_points=100, random_state=0)
        >>> pair = pairs[0]
        >>> pairs.layout, pair.name, pair.source.shape, pair.overlap
        ('geotransformer', 'kitchen:0-2', (100, 3), 0.9)
    """

    _extra_keys = ("scene", "target_id", "source_id", "info")
    _layout_help = property(lambda self: _LAYOUT_HELP)

    def __init__(
        self,
        root: str | os.PathLike,
        benchmark: str | os.PathLike = "3DMatch",
        *,
        layout: str = "auto",
        voxel_size: float | None = None,
        max_points: int | None = None,
        non_consecutive: bool = False,
        pair_list: str | None = None,
        scenes: Sequence[str] | None = None,
        random_state: Any = None,
    ) -> None:
        self.root = _check_root(root, "3DMatch", _LAYOUT_HELP)
        if not isinstance(benchmark, (str, os.PathLike)) or not str(benchmark):
            raise TypeError(f"benchmark must be a name such as '3DMatch' or '3DLoMatch' (or a path), got {benchmark!r}")
        self.benchmark = str(benchmark)
        self.benchmark_name = _benchmark_name(self.benchmark)
        check_option(layout, "layout", ("auto",) + THREEDMATCH_LAYOUTS)
        self.non_consecutive = check_bool(non_consecutive, "non_consecutive")
        self.pair_list = _check_pair_list(pair_list, self.benchmark, self.benchmark_name)
        self.scene_selection = wanted = _check_scenes(scenes)
        self._init_sampling(voxel_size, max_points, random_state)

        self.layout = self._detect(layout)
        records = {"geotransformer": self._read_geotransformer, "predator": self._read_predator,
                   "raw": self._read_raw}[self.layout]()
        present = tuple(dict.fromkeys(r["scene"] for r in records))
        if wanted is not None:
            missing = [s for s in wanted if s not in present]
            if missing:
                raise ValueError(f"scenes {missing} are not in {self.benchmark!r} under {str(self.root)!r}; "
                                 f"its scenes are {list(present)}")
            records = [r for r in records if r["scene"] in wanted]
        if self.pair_list is not None:
            chosen = THREEDMATCH_PAIR_LISTS[self.pair_list]
            records = [r for r in records if chosen.keeps(self.benchmark_name, r["scene"])]
        if non_consecutive:
            records = [r for r in records
                       if r["target_id"] is None or r["source_id"] is None or r["source_id"] - r["target_id"] != 1]
        if not records and (wanted is not None or self.pair_list is not None):
            raise ValueError(f"the selection (scenes={None if wanted is None else list(wanted)}, "
                             f"pair_list={self.pair_list!r}, non_consecutive={self.non_consecutive}) leaves no pair "
                             f"of {self.benchmark!r} under {str(self.root)!r}; its scenes are {list(present)}")
        if self.pair_list is not None and wanted is None:
            expected = THREEDMATCH_PAIR_LISTS[self.pair_list].num_pairs.get(self.benchmark_name)
            if expected is not None and len(records) != expected[int(self.non_consecutive)]:
                warnings.warn(
                    f"pair_list={self.pair_list!r} has {expected[int(self.non_consecutive)]} "
                    f"{'non-consecutive ' if self.non_consecutive else ''}pairs on {self.benchmark_name}, but "
                    f"{str(self.root)!r} gives {len(records)}: the results are not comparable with the paper's",
                    UserWarning, stacklevel=2,
                )
        self._records = records
        self.scenes = tuple(dict.fromkeys(r["scene"] for r in records))

    def __repr__(self) -> str:
        selection = "" if self.pair_list is None else f", pair_list={self.pair_list!r}"
        return (f"ThreeDMatchPairs(root={str(self.root)!r}, benchmark={self.benchmark!r}, layout={self.layout!r}, "
                f"{len(self)} pairs, {len(self.scenes)} scene(s), voxel_size={self.voxel_size}, "
                f"max_points={self.max_points}, non_consecutive={self.non_consecutive}{selection})")

    # ---------------------------------------------------------------------------------------------------
    # layouts
    # ---------------------------------------------------------------------------------------------------

    def _geotransformer_file(self) -> Path:
        return self.root / "metadata" / f"{self.benchmark}.pkl"

    def _predator_file(self) -> Path | None:
        b = Path(self.benchmark)
        for cand in (b if b.is_absolute() else self.root / b, self.root / f"{self.benchmark}.pkl",
                     self.root / f"{self.benchmark}_info.pkl"):
            if cand.suffix == ".pkl" and cand.is_file():
                return cand
        return None

    def _benchmark_dir(self) -> Path | None:
        for pattern in _BENCHMARK_DIRS:
            d = self.root / pattern.format(b=self.benchmark)
            if d.is_dir() and any(d.glob("*/gt.log")):
                return d
        return None

    def _detect(self, layout: str) -> str:
        found = {
            "geotransformer": self._geotransformer_file().is_file(),
            "predator": self._predator_file() is not None,
            "raw": self._benchmark_dir() is not None,
        }
        if layout == "auto":
            for name in THREEDMATCH_LAYOUTS:
                if found[name]:
                    return name
            raise FileNotFoundError(
                f"no 3DMatch benchmark {self.benchmark!r} under {str(self.root)!r}: looked for "
                f"{self._geotransformer_file()}, {self.root / (self.benchmark + '.pkl')} and "
                f"{self.root / self.benchmark}/<scene>/gt.log. Expected one of these layouts:\n{_LAYOUT_HELP}"
            )
        if not found[layout]:
            expected = {
                "geotransformer": str(self._geotransformer_file()),
                "predator": f"{self.root / (self.benchmark + '.pkl')} (or {self.benchmark}_info.pkl, or a path)",
                "raw": f"{self.root / self.benchmark}/<scene>/gt.log",
            }[layout]
            raise FileNotFoundError(
                f"layout={layout!r} needs {expected}, which does not exist. Expected layout:\n{_LAYOUT_HELP}"
            )
        return layout

    def _read_geotransformer(self) -> list[dict[str, Any]]:
        from ._unpickle import load_pickle

        path = self._geotransformer_file()
        meta = load_pickle(path)
        keys = ("scene_name", "frag_id0", "frag_id1", "pcd0", "pcd1", "rotation", "translation")
        if not isinstance(meta, (list, tuple)) or not all(isinstance(m, dict) for m in meta):
            raise ValueError(f"{str(path)!r} must hold a list of dicts (GeoTransformer metadata), got {type(meta).__name__}")
        out = []
        for n, m in enumerate(meta):
            missing = [k for k in keys if k not in m]
            if missing:
                raise ValueError(f"{str(path)!r} entry {n} lacks the key(s) {missing}; expected {list(keys) + ['overlap']}")
            scene, i, j = str(m["scene_name"]), int(m["frag_id0"]), int(m["frag_id1"])
            overlap = m.get("overlap")
            out.append(dict(
                name=f"{scene}:{i}-{j}", scene=scene, target_id=i, source_id=j,
                target_file=self.root / "data" / str(m["pcd0"]), source_file=self.root / "data" / str(m["pcd1"]),
                T_target_source=_make_T(m["rotation"], m["translation"], f"{path} entry {n}"),
                overlap=None if overlap is None else float(overlap),
            ))
        return out

    def _read_predator(self) -> list[dict[str, Any]]:
        from ._unpickle import load_pickle

        path = self._predator_file()
        info = load_pickle(path)
        keys = ("src", "tgt", "rot", "trans")
        if not isinstance(info, dict) or any(k not in info for k in keys):
            got = sorted(info) if isinstance(info, dict) else type(info).__name__
            raise ValueError(f"{str(path)!r} must hold a dict with keys src, tgt, rot, trans (and overlap), got {got}")
        n = len(info["src"])
        overlaps = info.get("overlap")
        if any(len(info[k]) != n for k in keys) or (overlaps is not None and len(overlaps) != n):
            raise ValueError(f"{str(path)!r}: src, tgt, rot, trans and overlap must have the same length")
        out = []
        for k in range(n):
            src, tgt = str(info["src"][k]), str(info["tgt"][k])
            scene = Path(tgt).parent.name
            if scene == "fragments":
                scene = Path(tgt).parent.parent.name
            i, j = _frag_id(tgt), _frag_id(src)
            out.append(dict(
                name=f"{scene}:{i}-{j}", scene=scene, target_id=i, source_id=j,
                target_file=self.root / tgt, source_file=self.root / src,
                T_target_source=_make_T(info["rot"][k], info["trans"][k], f"{path} entry {k}"),
                overlap=None if overlaps is None else float(overlaps[k]),
            ))
        return out

    def _read_raw(self) -> list[dict[str, Any]]:
        from ..metrics import read_gt_info, read_gt_log

        bench = self._benchmark_dir()
        out = []
        for scene_dir in sorted(p.parent for p in bench.glob("*/gt.log")):
            scene = scene_dir.name
            gt = read_gt_log(scene_dir / "gt.log")
            info = read_gt_info(scene_dir / "gt.info") if (scene_dir / "gt.info").is_file() else {}
            overlaps = _read_overlap_log(scene_dir / "gt_overlap.log")
            if not gt:
                continue
            template = self._fragment_template(scene, next(iter(gt)))
            for (i, j), T in gt.items():
                rec = dict(
                    name=f"{scene}:{i}-{j}", scene=scene, target_id=i, source_id=j,
                    target_file=self.root / template.format(scene=scene, i=i),
                    source_file=self.root / template.format(scene=scene, i=j),
                    T_target_source=T, overlap=overlaps.get((i, j)),
                )
                if (i, j) in info:
                    rec["info"] = info[(i, j)]
                out.append(rec)
        return out

    def _fragment_template(self, scene: str, ij: tuple[int, int]) -> str:
        for template in _FRAGMENT_TEMPLATES:
            if all((self.root / template.format(scene=scene, i=i)).is_file() for i in ij):
                return template
        tried = "\n".join(f"  <root>/{t.format(scene=scene, i=ij[0])}" for t in _FRAGMENT_TEMPLATES)
        raise FileNotFoundError(
            f"no fragments of scene {scene!r} under {str(self.root)!r} (pair {ij}); looked for:\n{tried}"
        )


def _benchmark_name(benchmark: str) -> str | None:
    """``"3DMatch"`` / ``"3DLoMatch"`` for those benchmarks (also named by a pickle path), else None."""
    stem = Path(benchmark).name
    for suffix in (".pkl", "_info"):
        if stem.lower().endswith(suffix.lower()):
            stem = stem[: -len(suffix)]
    return next((b for b in _BENCHMARK_NAMES if stem.lower() == b.lower()), None)


def _check_pair_list(pair_list: Any, benchmark: str, name: str | None) -> str | None:
    if pair_list is None:
        return None
    if not isinstance(pair_list, str):
        raise TypeError(f"pair_list must be None or a name of THREEDMATCH_PAIR_LISTS "
                        f"({', '.join(map(repr, THREEDMATCH_PAIR_LISTS))}), got {type(pair_list).__name__}")
    check_option(pair_list, "pair_list", tuple(THREEDMATCH_PAIR_LISTS))
    if name is None:
        raise ValueError(f"pair_list={pair_list!r} selects test scenes of the 3DMatch or 3DLoMatch benchmark; "
                         f"benchmark {benchmark!r} is neither: leave pair_list=None (or use scenes=)")
    return pair_list


def _check_scenes(scenes: Any) -> tuple[str, ...] | None:
    if scenes is None:
        return None
    if isinstance(scenes, str):
        raise TypeError(f"scenes must be a list of scene names, got the str {scenes!r}: write scenes=[{scenes!r}]")
    try:
        names = tuple(scenes)
    except TypeError:
        raise TypeError(f"scenes must be None or a list of scene names, got {type(scenes).__name__}") from None
    bad = [s for s in names if not isinstance(s, str)]
    if bad:
        raise TypeError(f"scenes must hold scene names (str), got {bad[0]!r}")
    if not names:
        raise ValueError("scenes is empty; pass None for every scene, or at least one scene name")
    return names


def _frag_id(path: str) -> int | None:
    m = _FRAG_ID.search(Path(path).name)
    return int(m.group(1)) if m else None


def _read_overlap_log(path: Path) -> dict[tuple[int, int], float]:
    """``gt_overlap.log``: rows ``i j overlap`` (empty dict when the file is absent)."""
    if not path.is_file():
        return {}
    out = {}
    for no, line in enumerate(path.read_text().splitlines(), start=1):
        vals = line.split()
        if not vals:
            continue
        if len(vals) != 3:
            raise ValueError(f"{path}:{no}: expected 'i j overlap', got {line!r}")
        try:
            out[(int(vals[0]), int(vals[1]))] = float(vals[2])
        except ValueError:
            raise ValueError(f"{path}:{no}: expected 'i j overlap' (two integers, a number), got {line!r}") from None
    return out


_LAYOUT_HELP = """\
  geotransformer: <root>/metadata/<benchmark>.pkl + <root>/data/<pcd0|pcd1> (.pth)
  predator:       <root>/<benchmark>.pkl (dict src, tgt, rot, trans, overlap) + <root>/<src|tgt> (.pth)
  raw:            <root>/<benchmark>/<scene>/gt.log [gt.info, gt_overlap.log]
                  + <root>/fragments/<scene>/cloud_bin_<i>.ply (or <root>/<scene>/cloud_bin_<i>.ply, ...)"""
