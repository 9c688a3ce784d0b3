"""The restricted unpickler and the safe .pth loader of the benchmark readers."""

from __future__ import annotations

import collections
import os
import pickle
import sys

import numpy as np
import pytest

from pcreg.data._unpickle import ALLOWED_GLOBALS, load_pickle, load_pth
from pcreg.exceptions import UnsafePickleError


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_plain_data_and_numpy_round_trip(tmp_path):
    data = {
        "src": ["test/a/cloud_bin_0.pth"], "rot": np.eye(3)[None], "trans": np.zeros((1, 3, 1), np.float32),
        "overlap": [np.float64(0.5)], "ids": (np.int64(3), 4), "od": collections.OrderedDict(a=1),
        "misc": {1.5, frozenset({2})}, "raw": b"\x00\x01", "c": 1 + 2j,
    }
    for protocol in (2, 4, pickle.HIGHEST_PROTOCOL):
        p = tmp_path / f"meta{protocol}.pkl"
        p.write_bytes(pickle.dumps(data, protocol=protocol))
        out = load_pickle(p)
        assert out["src"] == data["src"] and out["raw"] == data["raw"] and out["od"] == data["od"]
        np.testing.assert_array_equal(out["rot"], data["rot"])
        assert out["trans"].dtype == np.float32 and out["overlap"][0] == 0.5
        assert int(out["ids"][0]) == 3 and out["misc"] == data["misc"]


def test_old_numpy_core_names_are_accepted(tmp_path):
    # numpy < 2 writes numpy.core.multiarray._reconstruct: rewrite a numpy-2 pickle to those names
    blob = pickle.dumps(np.arange(4.0), protocol=2).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert b"numpy.core.multiarray" in blob
    p = tmp_path / "old.pkl"
    p.write_bytes(blob)
    np.testing.assert_array_equal(load_pickle(p), np.arange(4.0))


@pytest.mark.parametrize("protocol", [0, 2, 4])
def test_malicious_pickle_is_refused_and_never_executed(tmp_path, protocol):
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps([{"scene_name": "x", "payload": _Evil(marker)}], protocol=protocol))
    with pytest.raises(UnsafePickleError, match=r"(posix|os|nt)\.system"):
        load_pickle(p)
    assert not marker.exists()
    assert issubclass(UnsafePickleError, ValueError)


@pytest.mark.parametrize("glob", [("builtins", "eval"), ("builtins", "getattr"), ("subprocess", "Popen"),
                                  ("numpy", "load"), ("numpy.lib.npyio", "load"), ("builtins", "__import__")])
def test_other_globals_are_refused(tmp_path, glob):
    module, name = glob
    assert glob not in ALLOWED_GLOBALS
    p = tmp_path / "g.pkl"
    p.write_bytes(b"c" + module.encode() + b"\n" + name.encode() + b"\n.")  # protocol 0 GLOBAL opcode
    with pytest.raises(UnsafePickleError, match=f"{module}.{name}"):
        load_pickle(p)


def test_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        load_pickle(tmp_path / "nope.pkl")
    with pytest.raises(TypeError, match="path"):
        load_pickle(3)
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle at all")
    with pytest.raises(ValueError, match="not a readable pickle"):
        load_pickle(bad)


def test_load_pth_numpy_and_tensor(tmp_path):
    torch = pytest.importorskip("torch")
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    torch.save(pts, tmp_path / "a.pth")
    torch.save(torch.from_numpy(pts.astype(np.float64)), tmp_path / "b.pth")
    a, b = load_pth(tmp_path / "a.pth"), load_pth(tmp_path / "b.pth")
    assert isinstance(a, np.ndarray) and a.dtype == np.float32
    assert isinstance(b, np.ndarray) and b.dtype == np.float64
    np.testing.assert_array_equal(a, pts)
    np.testing.assert_allclose(b, pts)


def test_load_pth_refuses_code(tmp_path):
    torch = pytest.importorskip("torch")
    marker = tmp_path / "pwned"
    torch.save({"points": _Evil(marker)}, tmp_path / "evil.pth")
    with pytest.raises(ValueError, match="weights_only"):
        load_pth(tmp_path / "evil.pth")
    assert not marker.exists()


def test_load_pth_without_torch(tmp_path, monkeypatch):
    torch = pytest.importorskip("torch")
    pts = np.arange(12.0).reshape(4, 3)
    torch.save(pts, tmp_path / "a.pth")
    marker = tmp_path / "pwned"
    torch.save(_Evil(marker), tmp_path / "evil.pth")
    torch.save(torch.zeros(3), tmp_path / "tensor.pth")
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch now raises ImportError
    np.testing.assert_array_equal(load_pth(tmp_path / "a.pth"), pts)
    with pytest.raises(UnsafePickleError):
        load_pth(tmp_path / "evil.pth")
    assert not marker.exists()
    with pytest.raises(UnsafePickleError, match="install torch"):
        load_pth(tmp_path / "tensor.pth")
    (tmp_path / "legacy.pth").write_bytes(b"\x80\x02legacy")
    with pytest.raises(ValueError, match="zip-format"):
        load_pth(tmp_path / "legacy.pth")
