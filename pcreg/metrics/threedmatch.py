"""Readers for the 3DMatch / 3DLoMatch benchmark files ``gt.log`` and ``gt.info``.

Both files are plain text made of blocks, one block per fragment pair:

- ``gt.log``: a header line ``i j n`` (fragment ids and the scene's number of fragments), then the 4 rows of
  the 4x4 ground-truth transform that maps fragment ``j`` into fragment ``i`` (so ``T_target_source`` with
  target = fragment i, source = fragment j).
- ``gt.info``: the same header, then the 6 rows of the 6x6 information matrix used by
  `pcreg.metrics.rmse_3dmatch`.

Numbers are whitespace separated (tabs or spaces); blank lines are ignored.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["read_gt_log", "read_gt_info"]


def _read_blocks(path: Any, rows: int, what: str) -> dict[tuple[int, int], np.ndarray]:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path {str(path)!r} is not a file; expected a 3DMatch {what} file")
    lines = [
        (no, line.split())
        for no, line in enumerate(path.read_text().splitlines(), start=1)
        if line.strip()
    ]
    out: dict[tuple[int, int], np.ndarray] = {}
    k = 0
    while k < len(lines):
        no, head = lines[k]
        if len(head) != 3:
            raise ValueError(
                f"{path}:{no}: expected a block header 'i j n' (3 integers), got {len(head)} value(s): {' '.join(head)!r}"
            )
        try:
            i, j, _n = (int(v) for v in head)
        except ValueError:
            raise ValueError(f"{path}:{no}: block header must be 3 integers 'i j n', got {' '.join(head)!r}") from None
        if k + rows >= len(lines):
            raise ValueError(
                f"{path}:{no}: block ({i}, {j}) is truncated: expected {rows} rows of {rows} numbers after its header, "
                f"got {len(lines) - k - 1}"
            )
        mat = np.empty((rows, rows))
        for r in range(rows):
            rno, vals = lines[k + 1 + r]
            if len(vals) != rows:
                raise ValueError(
                    f"{path}:{rno}: row {r} of block ({i}, {j}) must hold {rows} numbers, got {len(vals)}"
                )
            try:
                mat[r] = [float(v) for v in vals]
            except ValueError:
                raise ValueError(f"{path}:{rno}: row {r} of block ({i}, {j}) holds a non-number: {' '.join(vals)!r}") from None
        if not np.isfinite(mat).all():
            raise ValueError(f"{path}:{no}: block ({i}, {j}) contains NaN or infinite values")
        if (i, j) in out:
            raise ValueError(f"{path}:{no}: pair ({i}, {j}) appears twice")
        out[(i, j)] = mat
        k += rows + 1
    return out


def read_gt_log(path: str | os.PathLike) -> dict[tuple[int, int], np.ndarray]:
    """Read a 3DMatch ``gt.log`` file: ground-truth poses keyed by fragment pair.

    Each block is a header ``i j n`` then 4 rows of 4 numbers; the matrix maps fragment ``j`` (source)
    into fragment ``i`` (target), i.e. it is ``T_target_source`` in pcreg's convention. The pairs keep the
    file's order. The benchmarks' RR skips consecutive pairs (``j - i == 1``); filter them yourself, e.g.
    ``{k: v for k, v in gt.items() if k[1] - k[0] > 1}``.

    Args:
        path: path to the file.

    Returns:
        dict mapping ``(i, j)`` to a float64 (4, 4) array.

    Shape:
        each value: (4, 4).

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed block (the message gives the line number), duplicate pair, NaN/inf.

    Examples:
        >>> import tempfile, pathlib
        >>> text = "0 2 3\\n1 0 0 0.5\\n0 1 0 0\\n0 0 1 0\\n0 0 0 1\\n"
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d, "gt.log"); _ = p.write_text(text)
        ...     gt = read_gt_log(p)
        >>> list(gt), float(gt[(0, 2)][0, 3])
        ([(0, 2)], 0.5)
    """
    return _read_blocks(path, 4, "gt.log")


def read_gt_info(path: str | os.PathLike) -> dict[tuple[int, int], np.ndarray]:
    """Read a 3DMatch ``gt.info`` file: the 6x6 information matrices keyed by fragment pair.

    Each block is a header ``i j n`` then 6 rows of 6 numbers. Pass the matrices to
    `pcreg.metrics.rmse_3dmatch` or as ``infos`` to `pcreg.metrics.registration_recall`.

    Args:
        path: path to the file.

    Returns:
        dict mapping ``(i, j)`` to a float64 (6, 6) array.

    Shape:
        each value: (6, 6).

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed block (the message gives the line number), duplicate pair, NaN/inf.

    Examples:
        >>> import tempfile, pathlib
        >>> rows = "\\n".join(" ".join("5000" if r == c else "0" for c in range(6)) for r in range(6))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d, "gt.info"); _ = p.write_text("0 2 3\\n" + rows + "\\n")
        ...     info = read_gt_info(p)
        >>> info[(0, 2)].shape, float(info[(0, 2)][0, 0])
        ((6, 6), 5000.0)
    """
    return _read_blocks(path, 6, "gt.info")
