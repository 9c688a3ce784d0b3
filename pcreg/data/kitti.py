"""KITTI odometry registration pairs, selected as FCGF / D3Feat / CAST do: :class:`KITTIPairs`.

Layout (the KITTI odometry benchmark: ``data_odometry_velodyne`` + ``data_odometry_calib`` +
``data_odometry_poses``)::

    <root>/sequences/<seq:02d>/velodyne/<frame:06d>.bin   float32 rows x y z intensity
    <root>/sequences/<seq:02d>/calib.txt                  a line "Tr: 12 numbers" (velodyne -> cam0)
    <root>/poses/<seq:02d>.txt                            12 numbers per frame: the cam0 pose (3x4)

Poses are moved into the LiDAR frame, ``T = Tr^-1 · T_cam0 · Tr``, and pair ``(i, j)`` gets
``T_target_source = T_i^-1 · T_j`` with target = frame ``i`` (the earlier one, CAST's ref) and source =
frame ``j``. Pairs are selected per sequence (:func:`select_kitti_pairs`). CAST also refines the poses by
ICP; ``refine=True`` does that with :func:`pcreg.solvers.icp`, or pass CAST's ``kitti_list`` file as
``pairs_file`` to use its refined poses (:func:`read_kitti_list`, :func:`write_kitti_list`).

Examples:
    >>> import numpy as np
    >>> from pcreg.data.kitti import select_kitti_pairs
    >>> positions = np.zeros((40, 3)); positions[:, 0] = np.arange(40.0)   # 1 m per frame along x
    >>> select_kitti_pairs(positions, min_distance=10.0, window=100)
    [(0, 10), (11, 21), (22, 32)]
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry import invert_transform
from ..validation import check_bool, check_scalar
from .pair import RegistrationPair
from .threedmatch import _BenchmarkPairs, _check_root, _prepare

__all__ = [
    "KITTIPairs",
    "KITTI_SPLITS",
    "KITTI_EXCLUDED_PAIRS",
    "select_kitti_pairs",
    "read_kitti_calib",
    "read_kitti_poses",
    "read_kitti_list",
    "write_kitti_list",
]

KITTI_SPLITS: dict[str, tuple[int, ...]] = {"train": (0, 1, 2, 3, 4, 5), "val": (6, 7), "test": (8, 9, 10)}
"""The sequences of each split (FCGF, D3Feat, Predator, GeoTransformer, CAST)."""

KITTI_EXCLUDED_PAIRS: tuple[tuple[int, int, int], ...] = ((8, 15, 58),)
"""``(seq, i, j)`` pairs the protocol drops (FCGF removes (8, 15, 58) from the test set)."""

REFINE_VOXEL_SIZE = 0.05
"""Voxel edge (m) of the clouds ICP refines on (CAST: 5 cm)."""
REFINE_THRESHOLD = 0.2
"""ICP correspondence distance (m) of the refinement (CAST: 0.2 m, point-to-point)."""
REFINE_MAX_ITERATIONS = 500
"""ICP iterations of the refinement (CAST: 500)."""

_LAYOUT_HELP = """\
  <root>/sequences/<seq:02d>/velodyne/<frame:06d>.bin   (float32 x y z intensity)
  <root>/sequences/<seq:02d>/calib.txt                  (line 'Tr: 12 numbers')
  <root>/poses/<seq:02d>.txt                            (12 numbers per frame, cam0 poses)"""


def _rows_to_T(rows: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


def read_kitti_calib(path: str | os.PathLike) -> np.ndarray:
    """Read the velodyne-to-cam0 transform ``Tr`` of a KITTI odometry ``calib.txt``.

    Args:
        path: the ``calib.txt`` file (its ``Tr:`` line, or ``Tr_velo_to_cam:``, holds 12 numbers).

    Returns:
        ``Tr`` as a (4, 4) float64 array: ``x_cam0 = Tr @ x_velo``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: no ``Tr`` line, or not 12 numbers.

    Examples:
        >>> import tempfile, pathlib
        >>> from pcreg.data.kitti import read_kitti_calib
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d, "calib.txt"); _ = p.write_text("P0: " + "0 " * 12 + "\\nTr: 1 0 0 5 0 1 0 0 0 0 1 0\\n")
        ...     float(read_kitti_calib(p)[0, 3])
        5.0
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"calib file {str(p)!r} does not exist; expected a KITTI odometry calib.txt with a 'Tr:' line")
    for no, line in enumerate(p.read_text().splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            try:
                vals = np.array([float(v) for v in rest.split()])
            except ValueError:
                raise ValueError(f"{p}:{no}: the Tr line holds a non-number: {line!r}") from None
            if vals.size != 12:
                raise ValueError(f"{p}:{no}: the Tr line must hold 12 numbers (a 3x4 matrix), got {vals.size}")
            return _rows_to_T(vals[None])[0]
    raise ValueError(f"{str(p)!r} has no 'Tr:' line (the velodyne-to-cam0 calibration)")


def read_kitti_poses(path: str | os.PathLike, Tr: Any = None) -> np.ndarray:
    """Read a KITTI odometry pose file (one 3x4 cam0 pose per line), optionally in the LiDAR frame.

    Args:
        path: ``poses/<seq>.txt``.
        Tr: the velodyne-to-cam0 calibration (4, 4) (:func:`read_kitti_calib`); given, the poses are moved
            into the LiDAR frame, ``Tr^-1 · T_cam0 · Tr``; None keeps the cam0 poses.

    Returns:
        (F, 4, 4) float64 poses, frame ``k`` -> world (the first frame's).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a line without 12 numbers.

    Examples:
        >>> import tempfile, pathlib
        >>> import numpy as np
        >>> from pcreg.data.kitti import read_kitti_poses
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d, "00.txt"); _ = p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\\n1 0 0 0 0 1 0 0 0 0 1 2\\n")
        ...     Tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])  # velo -> cam axes
        ...     read_kitti_poses(p, Tr)[1, :3, 3]     # 2 m along the camera's z = the LiDAR's x
        array([2., 0., 0.])
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pose file {str(p)!r} does not exist; expected KITTI odometry poses/<seq>.txt")
    rows = []
    for no, line in enumerate(p.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise ValueError(f"{p}:{no}: a pose line holds a non-number: {line!r}") from None
        if len(vals) != 12:
            raise ValueError(f"{p}:{no}: a pose line must hold 12 numbers (a 3x4 matrix), got {len(vals)}")
        rows.append(vals)
    T = _rows_to_T(np.array(rows, dtype=np.float64).reshape(-1, 12))
    if Tr is not None:
        Tr = np.asarray(Tr, dtype=np.float64)
        T = invert_transform(Tr) @ T @ Tr
    return T


def select_kitti_pairs(
    positions: Any, *, min_distance: float = 10.0, window: int = 100, frames: Any = None
) -> list[tuple[int, int]]:
    """Pick the registration pairs of one sequence as FCGF's / CAST's ``gen_kitti_data`` does.

    Start at the first frame. For the current frame ``i``, look at frames ``i .. i + window - 1`` (the
    original's slice ``i : i + window``) for the first one farther than ``min_distance`` from ``i``
    (Euclidean distance of the positions). None: move on to ``i + 1``. Found at ``f``: pair ``i`` with
    ``j = f - 1``, the frame just before it (so pairs are at most ``min_distance`` apart), and continue at
    ``j + 1``. A degenerate ``j == i`` (the very next frame already too far) or a ``j`` that is not an
    available frame moves on to ``i + 1``. The walk stops at the first unavailable frame.

    Args:
        positions: (F, 3) positions of frames 0 .. F-1 (FCGF uses the translations of the cam0 poses).
        min_distance: distance (> 0) a frame must exceed to end the search (10 m).
        window: number of frames searched from ``i`` on (>= 2).
        frames: the available frame indices (e.g. those with a velodyne file); None: all of 0 .. F-1.

    Returns:
        list of ``(i, j)`` with ``i < j``.

    Shape:
        positions: (F, 3).

    Raises:
        ValueError: misshaped positions, bad ``min_distance`` or ``window``.

    Examples:
        >>> import numpy as np
        >>> from pcreg.data.kitti import select_kitti_pairs
        >>> x = np.r_[np.arange(12.0), np.full(30, 11.0), 11 + np.arange(1, 13.0)]  # a stop halfway
        >>> select_kitti_pairs(np.c_[x, np.zeros((54, 2))])
        [(0, 10), (11, 51)]
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"positions must have shape (F, 3), got {pos.shape}")
    min_distance = check_scalar(min_distance, "min_distance", min=0.0, include_min=False)
    window = check_scalar(window, "window", kind=int, min=2)
    available = set(range(pos.shape[0])) if frames is None else {int(f) for f in frames}
    available &= set(range(pos.shape[0]))
    pairs: list[tuple[int, int]] = []
    if not available:
        return pairs
    i = min(available)
    while i in available:
        d = np.linalg.norm(pos[i:i + window] - pos[i], axis=1)
        far = np.flatnonzero(d > min_distance)
        if far.size == 0:
            i += 1
            continue
        j = i + int(far[0]) - 1
        if j <= i or j not in available:
            i += 1
            continue
        pairs.append((i, j))
        i = j + 1
    return pairs


def read_kitti_list(path: str | os.PathLike) -> list[tuple[int, int, int, np.ndarray]]:
    """Read a CAST ``kitti_list`` text file: rows ``seq i j`` followed by the 12 numbers of the 3x4 ``j -> i`` pose.

    Args:
        path: the text file (e.g. CAST's ``kitti_list/test.txt``).

    Returns:
        list of ``(seq, i, j, T_target_source)`` with a (4, 4) float64 transform (target = frame i).

    Raises:
        FileNotFoundError: no such file.
        ValueError: a row that is not 3 integers + 12 numbers.

    Examples:
        >>> import tempfile, pathlib
        >>> import numpy as np
        >>> from pcreg.data.kitti import read_kitti_list, write_kitti_list
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = write_kitti_list(pathlib.Path(d, "test.txt"), [(8, 0, 11, np.eye(4))])
        ...     [(s, i, j, T.shape) for s, i, j, T in read_kitti_list(p)]
        [(8, 0, 11, (4, 4))]
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"pair list {str(p)!r} does not exist; expected rows 'seq i j' + 12 numbers")
    out = []
    for no, line in enumerate(p.read_text().splitlines(), start=1):
        vals = line.split()
        if not vals:
            continue
        if len(vals) != 15:
            raise ValueError(f"{p}:{no}: expected 'seq i j' + 12 numbers (15 values), got {len(vals)}")
        try:
            seq, i, j = (int(float(v)) for v in vals[:3])
            T = _rows_to_T(np.array([float(v) for v in vals[3:]])[None])[0]
        except ValueError:
            raise ValueError(f"{p}:{no}: expected 'seq i j' + 12 numbers, got {line!r}") from None
        out.append((seq, i, j, T))
    return out


def write_kitti_list(path: str | os.PathLike, rows: Any) -> Path:
    """Write pairs as CAST's ``kitti_list`` rows: ``seq i j`` and the 12 numbers of the 3x4 ``j -> i`` pose.

    Args:
        path: the text file to write (its folder must exist).
        rows: iterable of ``(seq, i, j, T_target_source)`` with a (4, 4) or (3, 4) transform, e.g.
            ``KITTIPairs(...).pair_list(with_transforms=True)``.

    Returns:
        the path written.

    Examples:
        >>> import tempfile, pathlib
        >>> import numpy as np
        >>> from pcreg.data.kitti import write_kitti_list
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = write_kitti_list(pathlib.Path(d, "val.txt"), [(6, 0, 9, np.eye(4))])
        ...     p.read_text().split()[:5]
        ['6', '0', '9', '1', '0']
    """
    lines = []
    for seq, i, j, T in rows:
        T = np.asarray(T, dtype=np.float64)
        if T.shape not in ((4, 4), (3, 4)):
            raise ValueError(f"row ({seq}, {i}, {j}): the transform must be (4, 4) or (3, 4), got {T.shape}")
        nums = " ".join(f"{v:.10g}" for v in T[:3, :4].reshape(-1))
        lines.append(f"{int(seq)} {int(i)} {int(j)} {nums}")
    p = Path(path)
    p.write_text("\n".join(lines) + ("\n" if lines else ""))
    return p


def _check_sequences(split: Any) -> tuple[int, ...]:
    if isinstance(split, str):
        if split not in KITTI_SPLITS:
            raise ValueError(f"split must be one of {', '.join(map(repr, KITTI_SPLITS))} or a list of sequence numbers; "
                             f"got {split!r}")
        return KITTI_SPLITS[split]
    try:
        seqs = tuple(int(s) for s in split)
    except (TypeError, ValueError):
        raise TypeError(f"split must be 'train', 'val', 'test' or a list of sequence numbers, got {split!r}") from None
    if not seqs or any(s < 0 for s in seqs):
        raise ValueError(f"split must list at least one non-negative sequence number, got {split!r}")
    return seqs


class KITTIPairs(_BenchmarkPairs):
    """KITTI odometry LiDAR pairs about 10 m apart, with LiDAR-frame ground truth, read lazily.

    Pairs are chosen per sequence by :func:`select_kitti_pairs` on the positions of the cam0 poses (as
    FCGF's and CAST's generators), in the split's sequence order, then the pairs of
    :data:`KITTI_EXCLUDED_PAIRS` are dropped. With the published data this gives CAST's counts (train 1357,
    val 179, test 555) before ICP refinement. Alternatively ``pairs_file`` reads a CAST ``kitti_list``
    file (pairs and their refined poses) instead of selecting.

    Each item: target = frame ``i``, source = frame ``j`` (``i < j``), ``T_target_source = T_i^-1 T_j`` in the
    LiDAR frame, ``name`` ``"<seq:02d>:<i>-<j>"``, ``overlap`` None, extras ``seq``, ``target_frame``,
    ``source_frame``, ``target_intensity``, ``source_intensity`` (kept through ``min_range`` and
    ``max_points``; dropped when ``voxel_size`` is set).

    ``refine=True`` refines each pair's pose on first access with :func:`pcreg.solvers.icp` (point-to-point,
    :data:`REFINE_THRESHOLD` = 0.2 m, up to 500 iterations, both clouds on 5 cm voxels, from the pose
    ground truth), as CAST's generator did with Open3D, and caches it in memory: expect about a second or
    more per pair on a full 120k-point scan. For repeated use, write the refined list once with
    :func:`write_kitti_list` and pass it as ``pairs_file``.

    Args:
        root: the KITTI odometry folder (see the module docstring).
        split: ``"train"`` (00-05), ``"val"`` (06-07), ``"test"`` (08-10) or a list of sequence numbers.
        min_distance: pair-selection distance (m).
        window: frames searched per step (FCGF: 100).
        refine: refine the ground truth by ICP on access (see above).
        voxel_size: voxel edge (m) for subsampling each cloud on load, None for none.
        max_points: keep at most this many points per cloud (seeded random subset), None for all.
        min_range: drop the points closer than this to the sensor (m), None to keep all.
        exclude: ``(seq, i, j)`` pairs to drop.
        pairs_file: a CAST ``kitti_list`` file; given, its rows (restricted to the split's sequences) are the
            pairs and its transforms the ground truth.
        random_state: seed of the ``max_points`` subsets (None: fresh entropy fixed at construction).

    Attributes:
        sequences: the sequences read.
        pairs: list of ``(seq, i, j)``.
        metadata: one dict per pair (``name, seq, target_frame, source_frame, target_file, source_file,
            T_target_source``).

    Shape:
        Each item: source (N, 3), target (M, 3) float64, ``T_target_source`` (4, 4).

    Raises:
        FileNotFoundError: missing root, sequence folder, calib or pose file (the message shows the layout).
        ValueError: malformed calib/pose files, bad parameters.

    Examples:
        >>> import tempfile, pathlib
        >>> import numpy as np
        >>> from pcreg.io import write_points
        >>> from pcreg.data.kitti import KITTIPairs
        >>> root = pathlib.Path(tempfile.mkdtemp()); seq = root / "sequences" / "00"
        >>> (seq / "velodyne").mkdir(parents=True); (root / "poses").mkdir()
        >>> _ = (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\\n")
        >>> _ = (root / "poses" / "00.txt").write_text("".join(f"1 0 0 0 0 1 0 0 0 0 1 {2.0 * k}\\n" for k in range(8)))
        >>> scan = np.random.default_rng(0).uniform(-20, 20, (300, 3)).astype(np.float32)
        >>> for k in range(8):
        ...     _ = write_points(seq / "velodyne" / f"{k:06d}.bin", scan, attributes={"intensity": np.zeros(300)})
        >>> pairs = KITTIPairs(root, [0], min_distance=5.0)
        >>> pairs.pairs, pairs[0].name, float(pairs[0].T_target_source[2, 3])
        ([(0, 0, 2), (0, 3, 5)], '00:0-2', 4.0)
    """

    _extra_keys = ("seq", "target_frame", "source_frame")

    def __init__(
        self,
        root: str | os.PathLike,
        split: Any = "train",
        *,
        min_distance: float = 10.0,
        window: int = 100,
        refine: bool = False,
        voxel_size: float | None = None,
        max_points: int | None = None,
        min_range: float | None = None,
        exclude: Any = KITTI_EXCLUDED_PAIRS,
        pairs_file: str | os.PathLike | None = None,
        random_state: Any = None,
    ) -> None:
        self.root = _check_root(root, "KITTI odometry", _LAYOUT_HELP)
        self.split = split
        self.sequences = _check_sequences(split)
        self.min_distance = check_scalar(min_distance, "min_distance", min=0.0, include_min=False)
        self.window = check_scalar(window, "window", kind=int, min=2)
        self.refine = check_bool(refine, "refine")
        self.min_range = check_scalar(min_range, "min_range", min=0.0, allow_none=True)
        self.exclude = tuple(tuple(int(v) for v in e) for e in exclude)
        self.pairs_file = pairs_file
        self._init_sampling(voxel_size, max_points, random_state)
        self._refined: dict[int, np.ndarray] = {}

        records = []
        if pairs_file is not None:
            wanted = set(self.sequences)
            for seq, i, j, T in read_kitti_list(pairs_file):
                if seq in wanted and (seq, i, j) not in self.exclude:
                    records.append(self._record(seq, i, j, T))
        else:
            for seq in self.sequences:
                records.extend(self._select(seq))
        self._records = records
        self.pairs = [(r["seq"], r["target_frame"], r["source_frame"]) for r in records]

    def __repr__(self) -> str:
        return (f"KITTIPairs(root={str(self.root)!r}, split={self.split!r}, {len(self)} pairs, "
                f"min_distance={self.min_distance}, window={self.window}, refine={self.refine}, "
                f"voxel_size={self.voxel_size}, max_points={self.max_points}, min_range={self.min_range})")

    def _velodyne(self, seq: int, frame: int) -> Path:
        return self.root / "sequences" / f"{seq:02d}" / "velodyne" / f"{frame:06d}.bin"

    def _record(self, seq: int, i: int, j: int, T: np.ndarray) -> dict[str, Any]:
        return dict(name=f"{seq:02d}:{i}-{j}", seq=seq, target_frame=i, source_frame=j,
                    target_file=self._velodyne(seq, i), source_file=self._velodyne(seq, j), T_target_source=T)

    def _select(self, seq: int) -> list[dict[str, Any]]:
        seq_dir = self.root / "sequences" / f"{seq:02d}"
        velo = seq_dir / "velodyne"
        if not velo.is_dir():
            raise FileNotFoundError(f"sequence {seq:02d}: {str(velo)!r} is not a directory; expected\n{_LAYOUT_HELP}")
        Tr = read_kitti_calib(seq_dir / "calib.txt")
        cam = read_kitti_poses(self.root / "poses" / f"{seq:02d}.txt")
        lidar = invert_transform(Tr) @ cam @ Tr
        frames = sorted(int(p.stem) for p in velo.glob("*.bin") if p.stem.isdigit())
        out = []
        for i, j in select_kitti_pairs(cam[:, :3, 3], min_distance=self.min_distance, window=self.window, frames=frames):
            if (seq, i, j) in self.exclude:
                continue
            out.append(self._record(seq, i, j, invert_transform(lidar[i]) @ lidar[j]))
        return out

    def pair_list(self, with_transforms: bool = False) -> list[tuple]:
        """The pairs as ``(seq, i, j)``, or ``(seq, i, j, T_target_source)`` for :func:`write_kitti_list`.

        With ``refine=True`` the transforms are the refined ones (computing those not yet cached: slow).
        """
        if not check_bool(with_transforms, "with_transforms"):
            return list(self.pairs)
        return [(r["seq"], r["target_frame"], r["source_frame"], self._transform(k, r)) for k, r in enumerate(self._records)]

    def _load_scan(self, k: int, path: Path, which: int) -> tuple[np.ndarray, np.ndarray]:
        from ..io import read_points

        if not path.is_file():
            raise FileNotFoundError(f"velodyne scan {str(path)!r} does not exist; expected\n{_LAYOUT_HELP}")
        xyz, attrs = read_points(path, return_attributes=True)
        intensity = np.asarray(attrs.get("intensity", np.zeros(xyz.shape[0])), dtype=np.float64)
        if self.min_range is not None:
            keep = np.linalg.norm(xyz, axis=1) >= self.min_range
            xyz, intensity = xyz[keep], intensity[keep]
        if self.voxel_size is None and self.max_points is not None and xyz.shape[0] > self.max_points:
            rng = np.random.default_rng([self.seed, k, which])
            sel = np.sort(rng.choice(xyz.shape[0], self.max_points, replace=False))
            return np.ascontiguousarray(xyz[sel]), intensity[sel]
        if self.voxel_size is None:
            return xyz, intensity
        return _prepare(xyz, self.voxel_size, self.max_points, self.seed, k, which), None

    def _transform(self, k: int, rec: dict[str, Any]) -> np.ndarray:
        if not self.refine:
            return rec["T_target_source"]
        if k not in self._refined:
            from ..io import read_points
            from ..ops import grid_subsample
            from ..solvers import icp

            tgt = grid_subsample(read_points(rec["target_file"]), REFINE_VOXEL_SIZE).points
            src = grid_subsample(read_points(rec["source_file"]), REFINE_VOXEL_SIZE).points
            res = icp(src, tgt, rec["T_target_source"], max_correspondence_distance=REFINE_THRESHOLD,
                      max_iterations=REFINE_MAX_ITERATIONS)
            self._refined[k] = np.asarray(res.transformation, dtype=np.float64)
        return self._refined[k]

    def _pair(self, k: int, rec: dict[str, Any]) -> RegistrationPair:
        target, t_int = self._load_scan(k, rec["target_file"], 0)
        source, s_int = self._load_scan(k, rec["source_file"], 1)
        extras = {key: rec[key] for key in self._extra_keys}
        if t_int is not None:
            extras["target_intensity"], extras["source_intensity"] = t_int, s_int
        return RegistrationPair(source, target, self._transform(k, rec), name=rec["name"], extras=extras)
