"""Reading and writing point clouds and rigid transforms.

Point cloud formats, chosen by the file extension (see :data:`POINT_FORMATS`):

- ``.ply``: ASCII and binary (both endiannesses) read through pcreg's own numpy parser; written as binary
  little-endian. Every vertex property besides x, y, z is an attribute.
- ``.pcd``: PCL's format, v0.7 (and v0.6 headers), ``DATA ascii``, ``binary`` and ``binary_compressed``
  (LZF, decompressed in pure Python) read; written as ``binary``.
- ``.xyz``, ``.txt``, ``.pts``: whitespace- or comma-separated text, the first three columns are x, y, z
  (a first line holding only a point count, as in ``.pts``, is skipped).
- ``.npy``: an (N, 3+) array (or a structured array with fields x, y, z); ``.npz``: key ``points`` or the
  archive's single array, other per-point arrays are attributes.
- ``.bin``: KITTI Velodyne scans, float32 rows (x, y, z, intensity).
- ``.off``: the vertices of an OFF mesh (faces are ignored).
- ``.las``, ``.laz``: through laspy when installed (``pip install 'pcreg[las]'``).

Points are read as float64 by default and kept faithful: rows with NaN (common in organised PCD clouds)
stay unless ``drop_nonfinite=True``. Every write goes to a temporary file in the destination folder, then
``os.replace`` puts it in place, so a reader never sees a half-written file.

Examples:
    >>> from pcreg.data import sample_path
    >>> from pcreg.io import read_ply, read_points
    >>> fields = read_ply(sample_path("lidar_pair", "source.ply"))
    >>> sorted(fields)
    ['scalar_intensity', 'x', 'y', 'z']
    >>> points, attributes = read_points(sample_path("lidar_pair", "source.ply"), return_attributes=True)
    >>> points.shape, attributes["scalar_intensity"].shape
    ((69792, 3), (69792,))
"""

from __future__ import annotations

import contextlib
import io as _io
import os
import re
import secrets
import struct
import warnings
from pathlib import Path
from typing import Any, BinaryIO, Callable, Mapping, Union

import numpy as np

from ._array import to_numpy
from .validation import check_bool, check_points, check_transform

__all__ = [
    "POINT_FORMATS",
    "read_ply",
    "read_points",
    "read_transform",
    "write_points",
    "write_transform",
]

PathLike = Union[str, os.PathLike]
Attributes = dict[str, np.ndarray]

POINT_FORMATS: dict[str, str] = {
    ".ply": "PLY, ASCII or binary (written binary little-endian)",
    ".pcd": "PCL PCD v0.7, ascii / binary / binary_compressed (written binary)",
    ".xyz": "text, one point per line, first 3 columns x y z",
    ".txt": "text, as .xyz",
    ".pts": "text, as .xyz, with an optional first line holding the point count",
    ".npy": "numpy array (N, 3+)",
    ".npz": "numpy archive, key 'points' (or its single array) plus per-point attributes",
    ".bin": "KITTI Velodyne scan, float32 rows (x, y, z, intensity)",
    ".off": "OFF mesh, vertices only",
    ".las": "ASPRS LAS (needs laspy: pip install 'pcreg[las]')",
    ".laz": "compressed LAS (needs laspy with lazrs: pip install 'pcreg[las]')",
}
"""Point cloud extensions that :func:`read_points` and :func:`write_points` handle, with a description."""

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_LAS_HINT = "install it with: pip install 'pcreg[las]' (that is laspy[lazrs])"


# -- paths and atomic writes ----------------------------------------------------------------------------


def _as_path(path: Any, name: str = "path") -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name} must be a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def _existing_file(path: PathLike, name: str = "path") -> Path:
    p = _as_path(path, name)
    if not p.is_file():
        raise FileNotFoundError(f"{name} {str(p)!r} does not exist or is not a file")
    return p


def _extension(p: Path, name: str = "path") -> str:
    ext = p.suffix.lower()
    if ext not in POINT_FORMATS:
        raise ValueError(
            f"unknown point cloud extension {ext or '(none)'!r} for {name} {str(p)!r}; "
            f"supported: {', '.join(POINT_FORMATS)}"
        )
    return ext


def _atomic_write(path: PathLike, write: Callable[[BinaryIO], None], name: str = "path") -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, then move it onto ``path`` atomically.

    Missing parent folders are created. On any error the temporary file is removed and ``path`` is left as
    it was. The file gets the usual permissions (0o666 less the umask).
    """
    p = _as_path(path, name)
    if p.is_dir():
        raise IsADirectoryError(f"{name} {str(p)!r} is a folder; pass a file path")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return p


# -- PLY ------------------------------------------------------------------------------------------------


def read_ply(path: PathLike) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file into a dict of 1-D arrays, one per property.

    Supports ``ascii``, ``binary_little_endian`` and ``binary_big_endian``. Elements after the vertex
    element (faces, edges) are ignored.

    Args:
        path: the .ply file.

    Returns:
        ``{property name: (N,) array}`` in file order, with the file's dtypes (native byte order).

    Shape:
        each value: (N,), N = number of vertices.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a PLY file, no vertex element, or truncated data.

    Examples:
        >>> from pcreg.data import sample_path
        >>> from pcreg.io import read_ply
        >>> fields = read_ply(sample_path("lidar_pair", "target.ply"))
        >>> fields["x"].dtype, fields["x"].shape
        (dtype('float32'), (69088,))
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
            try:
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
            except IndexError:
                raise ValueError(f"{str(p)!r}: malformed PLY header line {line.strip()!r}") from None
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
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
                    table = np.loadtxt(rows, dtype=np.float64, ndmin=2)
            except ValueError as exc:
                raise ValueError(f"{str(p)!r}: malformed ASCII PLY vertex data ({exc})") from None
            if count and table.shape != (count, len(props)):
                raise ValueError(f"{str(p)!r}: expected {count} vertices of {len(props)} values, got {table.shape}")
            if not count:
                table = np.zeros((0, len(props)))
            return {n: table[:, i].astype(_PLY_TYPES[t]) for i, (n, _k, t) in enumerate(props)}
        endian = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, endian + _PLY_TYPES[t]) for n, _k, t in props])
        data = np.fromfile(fh, dtype=dtype, count=count)
    if data.shape[0] != count:
        raise ValueError(f"{str(p)!r}: truncated PLY file, expected {count} vertices, read {data.shape[0]}")
    return {n: data[n].astype(data[n].dtype.newbyteorder("=")) for n in dtype.names}


def _xyz_from_fields(fields: Mapping[str, np.ndarray], p: Path, what: str) -> tuple[np.ndarray, Attributes]:
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise ValueError(f"{str(p)!r}: {what} lack the properties {missing}")
    xyz = np.stack([fields["x"], fields["y"], fields["z"]], axis=1)
    return xyz, {k: v for k, v in fields.items() if k not in ("x", "y", "z")}


def _read_ply_points(p: Path) -> tuple[np.ndarray, Attributes]:
    return _xyz_from_fields(read_ply(p), p, "PLY vertices")


def _write_ply(fh: BinaryIO, points: np.ndarray, attrs: Attributes) -> None:
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], **attrs}
    dtype = np.dtype([(k, "<" + v.dtype.str[1:]) for k, v in columns.items()])
    table = np.empty(points.shape[0], dtype=dtype)
    for k, v in columns.items():
        table[k] = v
    header = ["ply", "format binary_little_endian 1.0", "comment written by pcreg", f"element vertex {len(table)}"]
    header += [f"property {_PLY_NAMES[v.dtype.str[1:]]} {k}" for k, v in columns.items()]
    fh.write(("\n".join(header + ["end_header"]) + "\n").encode("ascii"))
    fh.write(table.tobytes())


# -- PCD ------------------------------------------------------------------------------------------------


def _lzf_decompress(data: bytes, size: int) -> bytes:
    """Decompress LZF (liblzf's format, as PCL writes it) into exactly ``size`` bytes."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # a run of ctrl + 1 literal bytes
            if i + ctrl + 1 > n:
                raise ValueError("LZF literal run past the end of the data")
            out += data[i : i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF back-reference cut short")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError("LZF back-reference cut short")
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise ValueError("LZF back-reference before the start of the data")
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # overlapping copy: the last (len - ref) bytes repeat
            chunk = bytes(out[ref:])
            reps = -(-length // len(chunk))
            out += (chunk * reps)[:length]
        if len(out) > size:
            break
    if len(out) != size:
        raise ValueError(f"LZF data decompressed to {len(out)} bytes, expected {size}")
    return bytes(out)


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(p: Path) -> tuple[np.ndarray, Attributes]:
    raw = p.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{str(p)!r}: PCD header has no DATA line (not a PCD file, or cut short)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n = int(header.get("POINTS", [str(width * height)])[0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{str(p)!r}: malformed PCD header ({type(exc).__name__}: {exc}); "
                         "it needs FIELDS, SIZE, TYPE, WIDTH and DATA lines") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise ValueError(f"{str(p)!r}: PCD header lists {len(fields)} FIELDS but {len(sizes)} SIZE, "
                         f"{len(types)} TYPE and {len(counts)} COUNT entries")
    try:
        descr = []
        for k, (f, s, t, c) in enumerate(zip(fields, sizes, types, counts)):
            name = f"_pad{k}" if f == "_" else f
            base = "<" + _PCD_TYPES[(t, s)]
            descr.append((name, base) if c == 1 else (name, base, (c,)))
    except KeyError as exc:
        raise ValueError(f"{str(p)!r}: unsupported PCD field type/size {exc.args[0]}") from None
    dtype = np.dtype(descr)
    if data_kind == "ascii":
        text = raw[pos:].decode("ascii", errors="replace").splitlines()
        rows = [r for r in text if r.strip()]
        ncol = sum(counts)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                table = np.loadtxt(rows, dtype=np.float64, ndmin=2) if rows else np.zeros((0, ncol))
        except ValueError as exc:
            raise ValueError(f"{str(p)!r}: malformed ASCII PCD data ({exc})") from None
        if table.shape != (n, ncol):
            raise ValueError(f"{str(p)!r}: expected {n} points of {ncol} values (POINTS, COUNT), got {table.shape}")
        data = np.empty(n, dtype=dtype)
        col = 0
        for name, c in zip(dtype.names, counts):
            data[name] = table[:, col] if c == 1 else table[:, col : col + c]
            col += c
    elif data_kind == "binary":
        if len(raw) - pos < n * dtype.itemsize:
            raise ValueError(f"{str(p)!r}: truncated binary PCD, expected {n} points of {dtype.itemsize} bytes "
                             f"({n * dtype.itemsize} bytes), found {len(raw) - pos}")
        data = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
    elif data_kind == "binary_compressed":
        if len(raw) - pos < 8:
            raise ValueError(f"{str(p)!r}: truncated binary_compressed PCD (no size words after DATA)")
        packed, unpacked = struct.unpack_from("<II", raw, pos)
        if unpacked != n * dtype.itemsize or len(raw) - pos - 8 < packed:
            raise ValueError(f"{str(p)!r}: corrupt or truncated binary_compressed PCD: {packed} compressed "
                             f"bytes announced ({len(raw) - pos - 8} present) for {unpacked} bytes, "
                             f"expected {n * dtype.itemsize}")
        try:
            buf = _lzf_decompress(raw[pos + 8 : pos + 8 + packed], unpacked)
        except ValueError as exc:
            raise ValueError(f"{str(p)!r}: corrupt binary_compressed PCD ({exc})") from None
        data = np.empty(n, dtype=dtype)
        off = 0
        for name in dtype.names:  # stored field by field (all x, then all y, ...)
            sub = dtype.fields[name][0]
            data[name] = np.frombuffer(buf, dtype=sub, count=n, offset=off)
            off += n * sub.itemsize
    else:
        raise ValueError(f"{str(p)!r}: unknown PCD DATA kind {data_kind!r}; expected ascii, binary or "
                         "binary_compressed")
    cols = {name: np.array(data[name], dtype=data[name].dtype.newbyteorder("="))
            for name in dtype.names if not name.startswith("_pad")}
    return _xyz_from_fields(cols, p, "PCD FIELDS")


_PCD_CODES = {"f": "F", "i": "I", "u": "U"}


def _write_pcd(fh: BinaryIO, points: np.ndarray, attrs: Attributes) -> None:
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2], **attrs}
    n = points.shape[0]
    descr, sizes, types, counts = [], [], [], []
    for k, v in columns.items():
        c = 1 if v.ndim == 1 else v.shape[1]
        descr.append((k, "<" + v.dtype.str[1:]) if c == 1 else (k, "<" + v.dtype.str[1:], (c,)))
        sizes.append(str(v.dtype.itemsize))
        types.append(_PCD_CODES[v.dtype.kind])
        counts.append(str(c))
    table = np.empty(n, dtype=np.dtype(descr))
    for k, v in columns.items():
        table[k] = v
    header = [
        "# .PCD v0.7 - Point Cloud Data file format (written by pcreg)",
        "VERSION 0.7",
        "FIELDS " + " ".join(columns),
        "SIZE " + " ".join(sizes),
        "TYPE " + " ".join(types),
        "COUNT " + " ".join(counts),
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        "DATA binary",
    ]
    fh.write(("\n".join(header) + "\n").encode("ascii"))
    fh.write(table.tobytes())


# -- text, numpy, KITTI, OFF ----------------------------------------------------------------------------


def _load_table(rows: list[str] | Path, p: Path, what: str, **kwargs: Any) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(rows, dtype=np.float64, ndmin=2, **kwargs)
    except ValueError as exc:
        raise ValueError(
            f"{str(p)!r}: malformed {what} ({exc}); expected the same number (3 or more) of numbers on every line"
        ) from None
    if table.shape[0] and table.shape[1] < 3:
        raise ValueError(f"{str(p)!r}: {what} has {table.shape[1]} column(s); x, y, z need at least 3")
    return table


def _extra_columns(table: np.ndarray) -> Attributes:
    return {f"column{j}": table[:, j].copy() for j in range(3, table.shape[1])}


def _read_text(p: Path) -> tuple[np.ndarray, Attributes]:
    skip, delimiter = 0, None
    with open(p, "r", errors="replace") as fh:
        first: list[tuple[int, str]] = []  # (raw line index, content) of the first two data lines
        for index, line in enumerate(fh):
            s = line.split("#", 1)[0].strip()
            if s:
                first.append((index, s))
                if len(first) == 2:
                    break
    if first:
        delimiter = "," if "," in first[-1][1] else None
        tokens = first[0][1].replace(",", " ").split()
        if len(first) == 2 and len(tokens) == 1 and tokens[0].isdigit():
            skip = first[0][0] + 1  # a point-count line, as in .pts files
    table = _load_table(p, p, "text point data", delimiter=delimiter, skiprows=skip, comments="#")
    return table[:, :3], _extra_columns(table)


def _fmt(dtype: np.dtype) -> str:
    if dtype.kind in "iub":
        return "%d"
    return "%.17g"  # text is read back as float64: 17 digits give the stored value exactly (float32 too)


def _write_text(fh: BinaryIO, points: np.ndarray, attrs: Attributes, count_line: bool = False) -> None:
    columns = [points[:, 0], points[:, 1], points[:, 2], *attrs.values()]
    table = np.empty(points.shape[0], dtype=[(f"c{j}", c.dtype) for j, c in enumerate(columns)])
    for j, c in enumerate(columns):
        table[f"c{j}"] = c
    text = _io.TextIOWrapper(fh, encoding="ascii", newline="\n")
    if count_line:
        text.write(f"{points.shape[0]}\n")
    np.savetxt(text, table, fmt=[_fmt(c.dtype) for c in columns])
    text.flush()
    text.detach()


def _read_npy(p: Path) -> tuple[np.ndarray, Attributes]:
    try:
        arr = np.load(p, allow_pickle=False)
    except Exception as exc:
        raise ValueError(f"{str(p)!r}: not a readable .npy array ({type(exc).__name__}: {exc})") from None
    return _points_from_array(arr, p)


def _points_from_array(arr: np.ndarray, p: Path) -> tuple[np.ndarray, Attributes]:
    if arr.dtype.names:
        if arr.ndim != 1:
            raise ValueError(f"{str(p)!r}: expected a 1-D structured array, got shape {arr.shape}")
        return _xyz_from_fields({k: arr[k] for k in arr.dtype.names}, p, "structured array fields")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{str(p)!r}: expected an (N, 3) array, got shape {arr.shape}"
                         + ("; it looks transposed: save points.T" if arr.ndim == 2 and arr.shape[0] == 3 else ""))
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{str(p)!r}: expected a numeric array, got dtype {arr.dtype}")
    return arr[:, :3], _extra_columns(arr)


def _read_npz(p: Path) -> tuple[np.ndarray, Attributes]:
    try:
        with np.load(p, allow_pickle=False) as archive:
            arrays = {k: archive[k] for k in archive.files}
    except Exception as exc:
        raise ValueError(f"{str(p)!r}: not a readable .npz archive ({type(exc).__name__}: {exc})") from None
    if "points" in arrays:
        key = "points"
    elif len(arrays) == 1:
        key = next(iter(arrays))
    else:
        raise ValueError(f"{str(p)!r}: .npz archive has no 'points' array and several arrays "
                         f"({sorted(arrays)}); store the coordinates under the key 'points'")
    xyz, attrs = _points_from_array(arrays.pop(key), p)
    for k, v in arrays.items():
        if v.ndim >= 1 and v.shape[0] == xyz.shape[0] and v.dtype.kind in "biuf":
            attrs[k] = v
    return xyz, attrs


def _read_kitti(p: Path) -> tuple[np.ndarray, Attributes]:
    size = p.stat().st_size
    if size % 16:
        raise ValueError(f"{str(p)!r}: {size} bytes is not a whole number of KITTI rows (4 float32: x, y, z, "
                         "intensity, 16 bytes each); the file is truncated or not a KITTI Velodyne scan")
    rows = np.fromfile(p, dtype="<f4").reshape(-1, 4)
    return rows[:, :3], {"intensity": rows[:, 3].copy()}


def _write_kitti(fh: BinaryIO, points: np.ndarray, attrs: Attributes) -> None:
    rows = np.zeros((points.shape[0], 4), dtype="<f4")
    rows[:, :3] = points
    if "intensity" in attrs:
        rows[:, 3] = attrs["intensity"]
    fh.write(rows.tobytes())


def _read_off(p: Path) -> tuple[np.ndarray, Attributes]:
    with open(p, "r", errors="replace") as fh:
        text = fh.read()
    lines = (ln.split("#", 1)[0].strip() for ln in text.splitlines())
    lines = [ln for ln in lines if ln]
    if not lines or not re.match(r"^[A-Z0-9]*OFF\b", lines[0]):
        raise ValueError(f"{str(p)!r} is not an OFF file (it does not start with 'OFF')")
    words = lines[0].split()
    if "BINARY" in words:
        raise ValueError(f"{str(p)!r}: binary OFF is not supported; convert it to ASCII OFF or PLY (e.g. with meshlab)")
    rest, start = words[1:], 1
    if not rest:
        if len(lines) < 2:
            raise ValueError(f"{str(p)!r}: OFF file has no vertex/face count line")
        rest, start = lines[1].split(), 2
    try:
        nv = int(rest[0])
    except (ValueError, IndexError):
        raise ValueError(f"{str(p)!r}: malformed OFF count line {' '.join(rest)!r}") from None
    rows = lines[start : start + nv]
    if len(rows) < nv:
        raise ValueError(f"{str(p)!r}: truncated OFF file, expected {nv} vertices, found {len(rows)} lines")
    table = _load_table(rows, p, "OFF vertex data") if nv else np.zeros((0, 3))
    return table[:, :3], _extra_columns(table)


def _write_off(fh: BinaryIO, points: np.ndarray, attrs: Attributes) -> None:
    fh.write(f"OFF\n{points.shape[0]} 0 0\n".encode("ascii"))
    text = _io.TextIOWrapper(fh, encoding="ascii", newline="\n")
    np.savetxt(text, points, fmt=_fmt(points.dtype))
    text.flush()
    text.detach()


# -- LAS / LAZ ------------------------------------------------------------------------------------------


def _laspy(action: str):
    try:
        import laspy
    except ImportError:
        raise ImportError(f"{action} .las/.laz files needs laspy, which is not installed; {_LAS_HINT}") from None
    return laspy


def _read_las(p: Path) -> tuple[np.ndarray, Attributes]:
    laspy = _laspy("reading")
    try:
        las = laspy.read(p)
    except Exception as exc:
        if "backend" in str(exc).lower():
            raise ImportError(f"reading {str(p)!r} needs a LAZ backend for laspy ({exc}); {_LAS_HINT}") from None
        raise ValueError(f"{str(p)!r}: not a readable LAS/LAZ file ({type(exc).__name__}: {exc})") from None
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    attrs = {name: np.asarray(las[name]) for name in las.point_format.dimension_names if name not in ("X", "Y", "Z")}
    return xyz, attrs


def _las_scale(extent: np.ndarray) -> np.ndarray:
    """Power-of-ten scales that keep the integer coordinates of LAS within int32 (about 9 digits)."""
    extent = np.where(extent > 0, extent, 1.0)
    return 10.0 ** np.ceil(np.log10(extent / 2.0e9))


def _write_las(fh: BinaryIO, points: np.ndarray, attrs: Attributes, compress: bool) -> None:
    laspy = _laspy("writing")
    names = set(attrs)
    fmt = {(False, False): 0, (True, False): 1, (False, True): 2, (True, True): 3}[
        ("gps_time" in names, bool(names & {"red", "green", "blue"}))
    ]
    header = laspy.LasHeader(point_format=fmt, version="1.2")
    standard = set(header.point_format.dimension_names)
    extra = [k for k in attrs if k not in standard]
    if extra:
        header.add_extra_dims([laspy.ExtraBytesParams(name=k, type=attrs[k].dtype) for k in extra])
    lo = points.min(axis=0).astype(np.float64)
    header.offsets = lo
    header.scales = _las_scale(points.max(axis=0) - lo)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    for k, v in attrs.items():
        try:
            las[k] = v
        except Exception as exc:
            raise ValueError(f"attributes[{k!r}] does not fit the LAS field {k!r} ({exc}); convert it to the "
                             "LAS type, e.g. intensity as uint16") from None
    try:
        las.write(fh, do_compress=compress)
    except Exception as exc:
        if compress and "backend" in str(exc).lower():
            raise ImportError(f"writing .laz needs a LAZ backend for laspy ({exc}); {_LAS_HINT}") from None
        raise


# -- public API -----------------------------------------------------------------------------------------

_READERS: dict[str, Callable[[Path], tuple[np.ndarray, Attributes]]] = {
    ".ply": _read_ply_points, ".pcd": _read_pcd, ".xyz": _read_text, ".txt": _read_text, ".pts": _read_text,
    ".npy": _read_npy, ".npz": _read_npz, ".bin": _read_kitti, ".off": _read_off, ".las": _read_las,
    ".laz": _read_las,
}


def read_points(
    path: PathLike,
    dtype: Any = np.float64,
    *,
    return_attributes: bool = False,
    drop_nonfinite: bool = False,
) -> np.ndarray | tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read the xyz coordinates (and optionally the per-point attributes) of a point cloud file.

    The format follows the extension: see :data:`POINT_FORMATS` and the module docstring. Attributes are
    every other per-point field, with the file's dtypes: PLY properties and PCD fields by name (a PCD field
    with COUNT k > 1 gives an (N, k) array), ``"intensity"`` for KITTI ``.bin``, the LAS dimensions
    (``"intensity"``, ``"classification"``, ..., extra bytes), the other per-point arrays of an ``.npz``,
    and for formats without names (text, ``.npy``, ``.off``) the extra columns as ``"column3"``,
    ``"column4"``, ... (zero-based column index).

    Args:
        path: the file.
        dtype: float dtype of the returned coordinates (default float64).
        return_attributes: also return the attributes dict.
        drop_nonfinite: drop the points whose x, y or z is NaN or infinite (organised PCD clouds mark
            missing returns that way), with their attributes. By default the data comes back as stored,
            NaN included, and the registration functions reject it with a message pointing here.

    Returns:
        ``points``, or ``(points, attributes)`` when ``return_attributes``.

    Shape:
        - points: (N, 3)
        - each attribute: (N,) (or (N, k) for a PCD field with COUNT k, or an (N, k) ``.npz`` array)

    Raises:
        FileNotFoundError: no such file.
        TypeError: ``path`` is not a str or path, or ``dtype`` is not a float dtype.
        ValueError: unknown extension (the message lists the supported ones), empty file, corrupt or
            truncated content, wrong number of columns, no points.
        ImportError: a ``.las``/``.laz`` file without laspy installed.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> from pcreg.io import read_points, write_points
        >>> pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = write_points(f"{tmp}/scan.bin", pts, attributes={"intensity": np.ones(100)})
        ...     xyz, attrs = read_points(path, return_attributes=True)
        >>> xyz.dtype, xyz.shape, bool((xyz == pts).all()), attrs["intensity"][:2]
        (dtype('float64'), (100, 3), True, array([1., 1.], dtype=float32))
    """
    p = _existing_file(path)
    ext = _extension(p)
    return_attributes = check_bool(return_attributes, "return_attributes")
    drop_nonfinite = check_bool(drop_nonfinite, "drop_nonfinite")
    try:
        out_dtype = np.dtype(dtype)
    except TypeError:
        raise TypeError(f"dtype must be a numpy float dtype, got {dtype!r}") from None
    if out_dtype.kind != "f":
        raise TypeError(f"dtype must be a float dtype (e.g. np.float64 or np.float32), got {out_dtype}")
    if p.stat().st_size == 0:
        raise ValueError(f"path {str(p)!r} is empty (0 bytes); expected {POINT_FORMATS[ext]}")
    xyz, attrs = _READERS[ext](p)
    if xyz.shape[0] == 0:
        raise ValueError(f"{str(p)!r} holds no points")
    if drop_nonfinite:
        keep = np.isfinite(xyz).all(axis=1)
        if not keep.all():
            xyz = xyz[keep]
            attrs = {k: v[keep] for k, v in attrs.items()}
            if xyz.shape[0] == 0:
                raise ValueError(f"{str(p)!r} holds no points with finite coordinates")
    points = np.ascontiguousarray(xyz, dtype=out_dtype)
    if return_attributes:
        return points, {k: np.ascontiguousarray(v) for k, v in attrs.items()}
    return points


_LOSSLESS = {"i8": "i4", "u8": "u4", "b1": "u1", "f2": "f4"}


def _check_attributes(attributes: Any, n: int, ext: str) -> Attributes:
    if attributes is None:
        return {}
    if not isinstance(attributes, Mapping):
        raise TypeError(f"attributes must be a dict of name -> per-point array, got {type(attributes).__name__}")
    if ext in (".npy", ".off") and attributes:
        raise ValueError(f"attributes cannot be stored in a {ext} file (it holds coordinates only); "
                         "write .npz, .ply or .pcd to keep them")
    if ext == ".bin" and set(attributes) - {"intensity"}:
        raise ValueError(f"a KITTI .bin file stores only the attribute 'intensity', got {sorted(attributes)}; "
                         "write .ply, .pcd or .npz to keep the others")
    out: Attributes = {}
    for name, value in attributes.items():
        where = f"attributes[{name!r}]"
        if not isinstance(name, str) or not _NAME.match(name):
            raise ValueError(f"attribute names must be identifiers (letters, digits, _), got {name!r}")
        if name in ("x", "y", "z", "X", "Y", "Z") or (ext == ".npz" and name == "points"):
            raise ValueError(f"attribute name {name!r} is reserved for the coordinates; rename it")
        arr, _ = to_numpy(value)
        arr = np.asarray(arr)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"{where} must hold numbers, got dtype {arr.dtype}")
        if arr.ndim == 0 or arr.shape[0] != n:
            raise ValueError(f"{where} must have one value per point ({n}), got shape {arr.shape}")
        multi = ext in (".pcd", ".npz")
        if arr.ndim > 2 or (arr.ndim == 2 and not multi):
            raise ValueError(f"{where} must have shape ({n},) for {ext} (one column per attribute), got "
                             f"{arr.shape}; split it, e.g. {{'{name}_0': a[:, 0], ...}}, or write .pcd/.npz")
        if ext != ".npz":
            code = arr.dtype.str[1:]
            if code in _LOSSLESS:
                narrow = arr.astype(_LOSSLESS[code])
                if arr.dtype.kind in "iu" and not np.array_equal(narrow, arr):
                    raise ValueError(f"{where} has {arr.dtype} values that do not fit in {narrow.dtype}, the "
                                     f"widest integer {ext} stores here; write .npz to keep them")
                if ext != ".pcd" or code in ("b1", "f2"):
                    arr = narrow
        out[name] = np.ascontiguousarray(arr)
    return out


def write_points(path: PathLike, points: Any, *, attributes: Mapping[str, Any] | None = None) -> Path:
    """Write a point cloud (and per-point attributes) in the format of the extension, atomically.

    Coordinates keep their dtype where the format allows (float32 stays float32, other inputs become
    float64); KITTI ``.bin`` is always float32. PLY and PCD are written binary, text formats with 17
    significant digits, so every format but LAS reads back exactly (as float64). LAS/LAZ store integers
    with a power-of-ten scale chosen to keep about 9 significant digits of the cloud's extent.

    Attributes by format: ``.ply``, ``.pcd``, ``.npz``, ``.las``/``.laz`` keep names and dtypes (int64
    becomes int32 and bool uint8 where the format has no such type and the values fit; LAS fills its
    standard fields such as ``intensity`` and ``classification``, and stores others as extra bytes);
    text formats append them as columns (names are lost); ``.bin`` keeps only ``intensity``; ``.npy`` and
    ``.off`` take none.

    Args:
        path: destination file; missing parent folders are created. An existing file is replaced only
            once the new one is complete.
        points: the coordinates (numpy array, array-like or torch tensor), finite.
        attributes: optional ``{name: (N,) array}`` (``(N, k)`` allowed for ``.pcd`` and ``.npz``).

    Returns:
        The path written, as a ``pathlib.Path``.

    Shape:
        - points: (N, 3), N >= 1
        - each attribute: (N,) (or (N, k) for .pcd/.npz)

    Raises:
        TypeError: ``path`` is not a str or path; non-numeric points or attributes.
        ValueError: unknown extension (listing the supported ones), points not (N, 3), empty, NaN or
            infinite; attributes of the wrong length or not storable in the format.
        ImportError: ``.las``/``.laz`` without laspy.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> from pcreg.io import read_points, write_points
        >>> pts = np.random.default_rng(0).normal(size=(50, 3))
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     for ext in (".ply", ".pcd", ".xyz", ".npy", ".npz", ".off"):
        ...         assert (read_points(write_points(f"{tmp}/cloud{ext}", pts)) == pts).all()
    """
    p = _as_path(path)
    ext = _extension(p)
    arr, _ = to_numpy(points)
    arr = check_points(arr, "points", dtype=None)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    attrs = _check_attributes(attributes, arr.shape[0], ext)
    if ext == ".ply":
        writer = lambda fh: _write_ply(fh, arr, attrs)  # noqa: E731
    elif ext == ".pcd":
        writer = lambda fh: _write_pcd(fh, arr, attrs)  # noqa: E731
    elif ext in (".xyz", ".txt", ".pts"):
        writer = lambda fh: _write_text(fh, arr, attrs, count_line=ext == ".pts")  # noqa: E731
    elif ext == ".npy":
        writer = lambda fh: np.save(fh, arr, allow_pickle=False)  # noqa: E731
    elif ext == ".npz":
        writer = lambda fh: np.savez_compressed(fh, points=arr, **attrs)  # noqa: E731
    elif ext == ".bin":
        writer = lambda fh: _write_kitti(fh, arr, attrs)  # noqa: E731
    elif ext == ".off":
        writer = lambda fh: _write_off(fh, arr, attrs)  # noqa: E731
    else:
        _laspy("writing")  # fail before creating anything
        writer = lambda fh: _write_las(fh, arr, attrs, compress=ext == ".laz")  # noqa: E731
    return _atomic_write(p, writer)


def read_transform(path: PathLike) -> np.ndarray:
    """Read a rigid 4x4 transform written as 4 rows of 4 numbers (e.g. by :func:`write_transform`).

    Args:
        path: the text file.

    Returns:
        (4, 4) float64 array.

    Shape:
        returned: (4, 4)

    Raises:
        FileNotFoundError: no such file.
        ValueError: empty, not numbers, not 4x4, or not rigid.

    Examples:
        >>> from pcreg.data import sample_path
        >>> from pcreg.io import read_transform
        >>> read_transform(sample_path("lidar_pair", "T_target_source.txt")).shape
        (4, 4)
    """
    p = _existing_file(path)
    if p.stat().st_size == 0:
        raise ValueError(f"path {str(p)!r} is empty (0 bytes); expected 4 rows of 4 numbers")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            T = np.loadtxt(p, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{str(p)!r}: not a matrix of numbers ({exc})") from None
    return check_transform(T, name=f"transform in {p.name}")


def write_transform(path: PathLike, T: Any) -> Path:
    """Write a rigid transform as 4 text rows of 4 numbers (``%.17g``: it reads back bit for bit), atomically.

    Args:
        path: destination file (e.g. ``T_target_source.txt``); missing parent folders are created.
        T: the rigid transform (numpy array or torch tensor).

    Returns:
        The path written, as a ``pathlib.Path``.

    Shape:
        T: (4, 4)

    Raises:
        TypeError: ``path`` is not a str or path.
        ValueError: ``T`` is not a rigid (4, 4) transform.

    Examples:
        >>> import tempfile
        >>> from pcreg.geometry import random_transform
        >>> from pcreg.io import read_transform, write_transform
        >>> T = random_transform(0)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     same = read_transform(write_transform(f"{tmp}/T.txt", T))
        >>> bool((same == T).all())
        True
    """
    p = _as_path(path)
    arr, _ = to_numpy(T)
    arr = check_transform(arr, "T")
    text = "\n".join(" ".join("%.17g" % v for v in row) for row in arr) + "\n"
    return _atomic_write(p, lambda fh: fh.write(text.encode("ascii")))
