"""Reading point clouds and transforms from files.

Formats read here: PLY (ASCII and binary, any vertex properties) through a small numpy parser, and
``.npy`` arrays of shape (N, 3+). Transforms are 4x4 text matrices.

Example:
    >>> from pcreg.data import sample_path
    >>> from pcreg.io import read_ply
    >>> fields = read_ply(sample_path("lidar_pair", "source.ply"))
    >>> sorted(fields)
    ['scalar_intensity', 'x', 'y', 'z']
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

import numpy as np

from .validation import check_transform

__all__ = ["read_ply", "read_points", "read_transform"]

PathLike = Union[str, os.PathLike]

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _existing_file(path: PathLike, name: str = "path") -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name} must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} {str(p)!r} does not exist or is not a file")
    return p


def read_ply(path: PathLike) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file into a dict of 1-D arrays, one per property.

    Supports ``ascii``, ``binary_little_endian`` and ``binary_big_endian``. Elements after the vertex
    element (faces, edges) are ignored.

    Args:
        path: the .ply file.

    Returns:
        ``{property name: (N,) array}`` in file order, with the file's dtypes.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a PLY file, no vertex element, or truncated data.
    """
    p = _existing_file(path)
    with open(p, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise ValueError(f"{str(p)!r} is not a PLY file (it does not start with 'ply')")
        fmt = None
        elements: list[tuple[str, int, list[tuple[str, str | None, str]]]] = []
        while True:
            line = fh.readline()
            if not line:
                raise ValueError(f"{str(p)!r}: PLY header has no end_header line")
            words = line.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if not elements:
                    raise ValueError(f"{str(p)!r}: PLY property before any element")
                if words[1] == "list":
                    elements[-1][2].append((words[4], words[2], words[3]))
                else:
                    if words[1] not in _PLY_TYPES:
                        raise ValueError(f"{str(p)!r}: unknown PLY property type {words[1]!r}")
                    elements[-1][2].append((words[2], None, words[1]))
            elif words[0] == "end_header":
                break
        if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
            raise ValueError(f"{str(p)!r}: unsupported PLY format {fmt!r}")
        names = [e[0] for e in elements]
        if "vertex" not in names:
            raise ValueError(f"{str(p)!r}: PLY file has no vertex element")
        for name, _count, props in elements[: names.index("vertex")]:
            if props and fmt != "ascii":
                raise ValueError(f"{str(p)!r}: element {name!r} before the vertices is not supported")
        _, count, props = elements[names.index("vertex")]
        if any(kind is not None for _n, kind, _t in props):
            raise ValueError(f"{str(p)!r}: list properties in the vertex element are not supported")
        if fmt == "ascii":
            skip = sum(e[1] for e in elements[: names.index("vertex")])
            for _ in range(skip):
                fh.readline()
            rows = [fh.readline() for _ in range(count)]
            try:
                table = np.loadtxt(rows, dtype=np.float64, ndmin=2)
            except ValueError as exc:
                raise ValueError(f"{str(p)!r}: malformed ASCII PLY vertex data ({exc})") from None
            if table.shape != (count, len(props)):
                raise ValueError(f"{str(p)!r}: expected {count} vertices of {len(props)} values, got {table.shape}")
            return {n: table[:, i].astype(_PLY_TYPES[t]) for i, (n, _k, t) in enumerate(props)}
        endian = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, endian + _PLY_TYPES[t]) for n, _k, t in props])
        data = np.fromfile(fh, dtype=dtype, count=count)
    if data.shape[0] != count:
        raise ValueError(f"{str(p)!r}: truncated PLY file, expected {count} vertices, read {data.shape[0]}")
    return {n: data[n].astype(data[n].dtype.newbyteorder("=")) for n in dtype.names}


def read_points(path: PathLike, dtype: np.dtype | type = np.float64) -> np.ndarray:
    """Read the xyz coordinates of a point cloud file (.ply or .npy).

    Args:
        path: the file.
        dtype: dtype of the returned array.

    Returns:
        (N, 3) array.

    Raises:
        FileNotFoundError, ValueError: missing file, unknown extension, empty or malformed content.
    """
    p = _existing_file(path)
    ext = p.suffix.lower()
    if ext == ".ply":
        fields = read_ply(p)
        missing = [c for c in "xyz" if c not in fields]
        if missing:
            raise ValueError(f"{str(p)!r}: PLY vertices lack the properties {missing}")
        pts = np.stack([fields["x"], fields["y"], fields["z"]], axis=1)
    elif ext == ".npy":
        pts = np.load(p, allow_pickle=False)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"{str(p)!r}: expected an (N, 3) array, got shape {pts.shape}")
        pts = pts[:, :3]
    else:
        raise ValueError(f"unknown point cloud extension {ext!r} for {str(p)!r}; supported: .ply, .npy")
    if pts.shape[0] == 0:
        raise ValueError(f"{str(p)!r} holds no points")
    return np.ascontiguousarray(pts, dtype=dtype)


def read_transform(path: PathLike) -> np.ndarray:
    """Read a rigid 4x4 transform written as 4 rows of 4 numbers.

    Returns:
        (4, 4) float64 array.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not 4x4, or not rigid.
    """
    p = _existing_file(path)
    try:
        T = np.loadtxt(p, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{str(p)!r}: not a matrix of numbers ({exc})") from None
    return check_transform(T, name=f"transform in {p.name}")
