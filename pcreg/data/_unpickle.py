"""Safe loading of the benchmarks' pickled metadata and ``.pth`` point files.

The published 3DMatch metadata (GeoTransformer's ``metadata/*.pkl``, Predator's info pickles) are Python
pickles, and the fragments are ``torch.save``-d numpy arrays. A plain ``pickle.load`` of a file from the
internet runs whatever the file asks for, so pcreg never does one:

- :func:`load_pickle` uses a restricted :class:`pickle.Unpickler` whose ``find_class`` resolves only the
  globals listed in :data:`ALLOWED_GLOBALS`: plain builtin containers and scalars, ``collections.OrderedDict``,
  ``_codecs.encode`` (protocol-2 pickles spell ``bytes`` with it) and numpy's array, dtype and scalar
  reconstruction (``_reconstruct``, ``scalar``, protocol 5's ``_frombuffer``) (under both ``numpy.core`` and numpy 2's ``numpy._core`` names). Anything else raises
  :class:`UnsafePickleError` naming the refused global, before it is called.
- :func:`load_pth` reads a ``.pth`` file with ``torch.load(weights_only=True)`` and the same numpy globals
  allow-listed through ``torch.serialization.safe_globals``; tensors come back as numpy arrays. Without torch
  installed, a zip-format ``.pth`` holding only numpy data is read with :func:`load_pickle` on its
  ``data.pkl``.

Examples:
    >>> import pickle, tempfile, pathlib
    >>> import numpy as np
    >>> from pcreg.data import load_pickle
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = pathlib.Path(d, "meta.pkl")
    ...     _ = p.write_bytes(pickle.dumps([{"scene_name": "kitchen", "rotation": np.eye(3)}]))
    ...     meta = load_pickle(p)
    >>> meta[0]["scene_name"], meta[0]["rotation"].shape
    ('kitchen', (3, 3))
"""

from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import UnsafePickleError, error_message

__all__ = ["ALLOWED_GLOBALS", "load_pickle", "load_pth"]

_NUMPY_CORE_NAMES = ("_reconstruct", "scalar")

ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "bytes", "bytearray", "str", "int",
                               "float", "complex", "bool", "slice", "range")]
    + [("collections", "OrderedDict"), ("_codecs", "encode")]
    + [(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in _NUMPY_CORE_NAMES]
    + [(m, "_frombuffer") for m in ("numpy.core.numeric", "numpy._core.numeric")]
    + [("numpy", "ndarray"), ("numpy", "dtype")]
    + [("numpy.dtypes", type(np.dtype(c)).__name__) for c in "efdgbBhHiIlLqQ?"]
)
"""The ``(module, name)`` globals a pcreg pickle may reference: plain data and numpy arrays, nothing else."""


def _numpy_core():
    return getattr(np, "_core", None) or np.core  # numpy >= 2 names it _core; numpy.core is deprecated


def _resolve(module: str, name: str) -> Any:
    if module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        return getattr(_numpy_core().multiarray, name)
    if module in ("numpy.core.numeric", "numpy._core.numeric"):
        return getattr(_numpy_core().numeric, name)
    if module == "numpy.dtypes":
        import numpy.dtypes as dtypes

        return getattr(dtypes, name)
    if module == "numpy":
        return getattr(np, name)
    if module == "collections":
        import collections

        return getattr(collections, name)
    if module == "_codecs":
        import _codecs

        return getattr(_codecs, name)
    import builtins

    return getattr(builtins, name)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, path: str) -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:  # noqa: D401 - pickle API
        # Python 2 names, as protocol <= 2 pickles spell them ("__builtin__"); the allow-list applies after
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        else:
            module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) not in ALLOWED_GLOBALS:
            if module.split(".")[0] == "torch":
                raise UnsafePickleError(
                    f"{self._path!r} references {module}.{name} (torch tensors), which the restricted unpickler "
                    "does not rebuild: install torch to read it with torch.load(weights_only=True)"
                )
            raise UnsafePickleError(
                f"{self._path!r} references the global {module}.{name}, which pcreg refuses to load (it could run "
                "code); only plain data and numpy arrays are allowed. If you trust the file, convert it yourself "
                "to plain lists/dicts/arrays"
            )
        return _resolve(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(
            f"{self._path!r} holds persistent references (e.g. torch tensor storages), which the restricted "
            "unpickler cannot rebuild: install torch to read it with torch.load(weights_only=True)"
        )


def _as_file(path: Any, name: str = "path") -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name} must be a str or os.PathLike, got {type(path).__name__}")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} {str(p)!r} is not a file")
    return p


def _unpickle_bytes(data: bytes, label: str) -> Any:
    try:
        return _RestrictedUnpickler(io.BytesIO(data), label).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # corrupt, truncated or not a pickle at all
        raise ValueError(f"{label!r} is not a readable pickle ({type(exc).__name__}: {exc})") from None


def load_pickle(path: str | os.PathLike) -> Any:
    """Load a pickle that may hold only plain data and numpy arrays.

    Nothing outside :data:`ALLOWED_GLOBALS` is resolved, let alone called: a pickle whose ``__reduce__``
    names ``os.system`` (or any other function or class) raises before anything runs.

    Args:
        path: the pickle file.

    Returns:
        The unpickled object (lists, dicts, tuples, strings, numbers, numpy arrays and scalars).

    Raises:
        FileNotFoundError: no such file.
        TypeError: ``path`` is not a str or path.
        UnsafePickleError: (a ``ValueError``) the pickle references a refused global; the message names it.
        ValueError: the file is not a readable pickle.

    Examples:
        >>> import os, pickle, tempfile, pathlib
        >>> from pcreg.data import load_pickle
        >>> from pcreg.exceptions import UnsafePickleError
        >>> class Evil:
        ...     def __reduce__(self):
        ...         return (os.system, ("echo pwned",))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d, "evil.pkl"); _ = p.write_bytes(pickle.dumps(Evil()))
        ...     try:
        ...         load_pickle(p)
        ...     except UnsafePickleError as e:
        ...         print("refused:", "system" in str(e))
        refused: True
    """
    p = _as_file(path)
    return _unpickle_bytes(p.read_bytes(), str(p))


def _torch_safe_globals() -> list[Any]:
    core = _numpy_core().multiarray
    allowed: list[Any] = [core._reconstruct, core.scalar, np.ndarray, np.dtype]
    allowed += [(core._reconstruct, "numpy.core.multiarray._reconstruct"), (core.scalar, "numpy.core.multiarray.scalar")]
    allowed += [type(np.dtype(c)) for c in "efdgbBhHiIlLqQ?"]
    return allowed


def _to_numpy(obj: Any) -> Any:
    if type(obj).__module__.startswith("torch"):
        return obj.detach().cpu().numpy()
    return obj


def load_pth(path: str | os.PathLike) -> Any:
    """Load a ``.pth`` file holding numpy arrays or tensors, without running code from it.

    Uses ``torch.load(path, map_location="cpu", weights_only=True)`` with numpy's array reconstruction
    allow-listed (``torch.serialization.safe_globals``); a top-level tensor comes back as a numpy array.
    Without torch, a zip-format file holding only numpy data is read by :func:`load_pickle`'s restricted
    unpickler.

    Args:
        path: the ``.pth`` file (e.g. a 3DMatch fragment written by ``torch.save(points)``).

    Returns:
        The loaded object, a top-level tensor converted to numpy.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not loadable under ``weights_only=True`` (it would need arbitrary globals) or
            is corrupt; :class:`UnsafePickleError` on the torch-free path.

    Examples:
        >>> import tempfile, pathlib
        >>> import numpy as np
        >>> import torch
        >>> from pcreg.data import load_pth
        >>> with tempfile.TemporaryDirectory() as d:
        ...     p = pathlib.Path(d, "cloud_bin_0.pth"); torch.save(np.ones((5, 3), np.float32), p)
        ...     load_pth(p).shape
        (5, 3)
    """
    p = _as_file(path)
    try:
        import torch
    except ImportError:
        return _load_pth_without_torch(p)
    try:
        with torch.serialization.safe_globals(_torch_safe_globals()):
            obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError / RuntimeError for refused globals and bad files
        raise ValueError(
            f"{str(p)!r} could not be loaded with torch.load(weights_only=True): {error_message(exc)}. "
            "pcreg only reads .pth files holding numpy arrays or tensors"
        ) from None
    return _to_numpy(obj)


def _load_pth_without_torch(p: Path) -> Any:
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{str(p)!r} is not a zip-format .pth file; install torch to read legacy .pth files")
    with zipfile.ZipFile(p) as zf:
        names = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(names) != 1:
            raise ValueError(f"{str(p)!r} holds no single data.pkl: not a torch.save file")
        data = zf.read(names[0])
    return _unpickle_bytes(data, f"{p}:{names[0]}")
