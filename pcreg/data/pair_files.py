"""Your own pairs from files: a folder of ``.npz`` pairs, or a CSV manifest of cloud files and pose files.

:class:`PairFiles` is a lazy sequence of :class:`~pcreg.data.RegistrationPair` for ``pcreg evaluate --data
pairs:PATH`` and for any Registrator's ``score`` / :func:`~pcreg.registration.evaluate`:

- a **folder**: every ``*.npz`` file in it (sorted by name) holds one pair: ``source`` (N, 3),
  ``target`` (M, 3), ``T_target_source`` (4, 4) and optionally ``voxel_size`` (a scalar);
- a **manifest** ``.csv`` with a header row and the columns ``source,target,T_target_source[,voxel_size]``:
  paths of any cloud :func:`pcreg.io.read_points` reads, and of a 4x4 text file (:func:`pcreg.io.read_transform`);
  relative paths are relative to the manifest's folder.

Everything that can be checked without reading the clouds is checked when the object is built (files
exist, keys and columns are there, every pose is a rigid 4x4, voxel sizes are positive), so a bad input
fails before any work starts, with a one-line message naming the file; an unreadable cloud fails when its
pair is read, naming the file too. A pair's voxel size, when given, is in ``extras["voxel_size"]``.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import error_message
from ..validation import check_bool, check_transform
from .pair import RegistrationPair

__all__ = ["PairFiles", "NPZ_KEYS", "MANIFEST_COLUMNS"]

NPZ_KEYS = ("source", "target", "T_target_source")
"""Arrays every ``.npz`` pair file must hold (``voxel_size`` is optional)."""
MANIFEST_COLUMNS = ("source", "target", "T_target_source")
"""Columns every manifest must have (``voxel_size`` is optional)."""


class PairFiles:
    """Registration pairs read from a folder of ``.npz`` files or from a CSV manifest (see the module docstring).

    Args:
        path: a folder of ``*.npz`` pair files, or a ``.csv`` manifest.
        require_pose: whether every pair must have its ``T_target_source`` (default True, for evaluation);
            False accepts pairs without one (``pcreg register --pairs``): their ``T_target_source`` is None.

    Attributes:
        path: the folder or manifest.
        files: per pair, ``(source, target, pose)`` paths (an ``.npz`` pair: the same file three times).
        poses: per pair, the (4, 4) ground truth (None when absent and not required).
        voxel_sizes: per pair, the voxel size or None.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: an empty folder or manifest, a missing key, column or file, a pose that is not a rigid
            4x4, a voxel size that is not a positive number; the message names the file (and row).

    Examples:
        >>> import numpy as np, tempfile, pathlib
        >>> from pcreg.data import PairFiles
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> pts = np.random.default_rng(0).uniform(size=(50, 3))
        >>> np.savez(folder / "a.npz", source=pts, target=pts + [0.1, 0, 0], T_target_source=np.eye(4))
        >>> pairs = PairFiles(folder)
        >>> len(pairs), pairs[0].name, pairs[0].source.shape
        (1, 'a', (50, 3))
    """

    def __init__(self, path: str | os.PathLike, *, require_pose: bool = True) -> None:
        self.require_pose = check_bool(require_pose, "require_pose")
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"pairs path {str(self.path)!r} does not exist; give a folder of .npz pair files "
                                    "or a .csv manifest")
        if self.path.is_dir():
            self._kind = "npz"
            self._scan_folder()
        elif self.path.suffix.lower() == ".csv":
            self._kind = "csv"
            self._read_manifest()
        else:
            raise ValueError(f"pairs path {str(self.path)!r} is neither a folder of .npz pair files nor a .csv "
                             "manifest")

    # ------------------------------------------------------------------------------------------ building

    def _scan_folder(self) -> None:
        npz = sorted(self.path.glob("*.npz"))
        if not npz:
            raise ValueError(f"pairs folder {str(self.path)!r} has no .npz files; each file holds one pair "
                             f"({', '.join(NPZ_KEYS)}, optional voxel_size)")
        self.files, self.poses, self.voxel_sizes, self.names = [], [], [], []
        for f in npz:
            where = f"pair file {str(f)!r}"
            data = _open_npz(f)
            with data:
                missing = [k for k in NPZ_KEYS if k not in data.files
                           and (self.require_pose or k != "T_target_source")]
                if missing:
                    has = ", ".join(data.files) or "nothing"
                    raise ValueError(f"{where} misses {', '.join(missing)} (it has {has}); expected "
                                     f"{', '.join(NPZ_KEYS)} and optionally voxel_size")
                try:
                    pose = data["T_target_source"] if "T_target_source" in data.files else None
                    voxel = data["voxel_size"] if "voxel_size" in data.files else None
                except Exception as exc:  # an entry that is not a plain array (pickled objects, damage)
                    raise ValueError(f"{where} is not a readable .npz file ({error_message(exc)})") from None
            self.files.append((f, f, f))
            self.poses.append(None if pose is None else _pose(pose, where))
            self.voxel_sizes.append(_voxel(voxel, where))
            self.names.append(f.stem)

    def _read_manifest(self) -> None:
        where = f"manifest {str(self.path)!r}"
        try:
            with open(self.path, newline="") as fh:
                rows = list(csv.reader(fh))
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{where} is not a readable CSV file ({error_message(exc)})") from None
        rows = [r for r in rows if any(c.strip() for c in r)]
        if not rows:
            raise ValueError(f"{where} is empty; expected a header {','.join(MANIFEST_COLUMNS)}[,voxel_size] and "
                             "one row per pair")
        header = [c.strip() for c in rows[0]]
        needed = MANIFEST_COLUMNS if self.require_pose else MANIFEST_COLUMNS[:2]
        missing = [c for c in needed if c not in header]
        if missing:
            raise ValueError(f"{where}: the header {','.join(header)!r} misses the column(s) {', '.join(missing)}; "
                             f"expected {','.join(MANIFEST_COLUMNS)}[,voxel_size]")
        if len(rows) == 1:
            raise ValueError(f"{where} lists no pairs (only its header)")
        col = {c: header.index(c) for c in header}
        base = self.path.parent
        self.files, self.poses, self.voxel_sizes, self.names = [], [], [], []
        from ..io import read_transform

        for line, row in enumerate(rows[1:], start=2):
            at = f"{where}, row {line}"
            if len(row) < len(header):
                raise ValueError(f"{at}: {len(row)} values for {len(header)} columns")
            paths: list[Path | None] = []
            for c in MANIFEST_COLUMNS:
                cell = row[col[c]].strip() if c in col else ""
                if not cell and c == "T_target_source" and not self.require_pose:
                    paths.append(None)
                    continue
                p = Path(cell)
                p = p if p.is_absolute() else base / p
                if not cell or not p.is_file():
                    raise ValueError(f"{at}: the {c} file {str(p) if cell else '(empty)'!r} does not exist")
                paths.append(p)
            pose = None
            if paths[2] is not None:
                try:
                    pose = read_transform(paths[2])
                except (ValueError, OSError) as exc:
                    raise ValueError(f"{at}: the pose file {str(paths[2])!r}: {error_message(exc)}") from None
            voxel = row[col["voxel_size"]].strip() if "voxel_size" in col else ""
            self.files.append(tuple(paths))
            self.poses.append(pose)
            self.voxel_sizes.append(_voxel(voxel or None, at))
            self.names.append(f"{paths[0].stem}-{paths[1].stem}")

    # ------------------------------------------------------------------------------------------ sequence

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> RegistrationPair:
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"PairFiles indices must be integers, got {type(index).__name__}")
        i = int(index)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs")
        source_path, target_path, _ = self.files[i]
        if self._kind == "npz":
            with _open_npz(source_path) as data:
                try:
                    source, target = data["source"], data["target"]
                except Exception as exc:
                    raise ValueError(f"pair file {str(source_path)!r} is not a readable .npz file "
                                     f"({error_message(exc)})") from None
            clouds = ((source, source_path, "source"), (target, source_path, "target"))
        else:
            from ..io import read_points

            clouds = []
            for p, what in ((source_path, "source"), (target_path, "target")):
                try:
                    clouds.append((read_points(p), p, what))
                except (ValueError, OSError) as exc:
                    raise ValueError(f"pair {i} of {str(self.path)!r}: the {what} file {str(p)!r}: "
                                     f"{error_message(exc)}") from None
        checked = []
        for points, p, what in clouds:
            arr = np.asarray(points)
            if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] == 0 or not np.issubdtype(arr.dtype, np.number):
                raise ValueError(f"pair {i}: {what} in {str(p)!r} must be a non-empty (N, 3) array of numbers, "
                                 f"got {arr.dtype} {arr.shape}")
            checked.append(arr)
        extras: dict[str, Any] = {}
        if self.voxel_sizes[i] is not None:
            extras["voxel_size"] = self.voxel_sizes[i]
        return RegistrationPair(checked[0], checked[1], self.poses[i], name=self.names[i], extras=extras)

    def __repr__(self) -> str:
        return f"PairFiles({str(self.path)!r}, {len(self)} pairs)"


def _open_npz(path: Path):
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # not a zip archive, damaged, unreadable
        raise ValueError(f"pair file {str(path)!r} is not a readable .npz file ({error_message(exc)})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"pair file {str(path)!r} is a single .npy array, not an .npz archive of "
                         f"{', '.join(NPZ_KEYS)}")
    return data


def _pose(value: Any, where: str) -> np.ndarray:
    try:
        return check_transform(np.asarray(value, dtype=np.float64), "T_target_source")
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: {error_message(exc)}") from None


def _voxel(value: Any, where: str) -> float | None:
    if value is None:
        return None
    try:
        v = float(np.asarray(value, dtype=np.float64).reshape(()))
    except (ValueError, TypeError):
        raise ValueError(f"{where}: voxel_size must be one positive number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{where}: voxel_size must be a positive number, got {v}")
    return v
