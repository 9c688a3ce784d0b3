"""pcreg.viz: headless PNGs of registrations and serialization paths, and their input checks."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from pcreg.geometry import random_transform
from pcreg.viz import render_registration, render_serialization

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def toy_pair():
    rng = np.random.default_rng(0)
    target = rng.normal(size=(3000, 3)) * [8.0, 4.0, 0.3]
    T = random_transform(1, max_angle=25.0, max_translation=2.0)
    source = (target - T[:3, 3]) @ T[:3, :3]  # target = source @ R.T + t
    return source, target, T


def test_render_registration_writes_a_png(tmp_path, toy_pair):
    source, target, T = toy_pair
    path = render_registration(source, target, T, tmp_path / "sub" / "reg.png", T_init=np.eye(4),
                               title="toy pair", max_points=1500, dpi=50)
    assert path == tmp_path / "sub" / "reg.png"
    data = path.read_bytes()
    width, height = _png_size(data)
    assert 500 <= width <= 600 and 200 <= height <= 800
    assert len(data) > 10_000
    assert sorted(p.name for p in path.parent.iterdir()) == ["reg.png"]  # no temporary file left


def test_render_registration_is_deterministic(tmp_path, toy_pair):
    source, target, T = toy_pair
    a = render_registration(source, target, T, tmp_path / "a.png", max_points=500, dpi=30).read_bytes()
    b = render_registration(source, target, T, str(tmp_path / "b.png"), max_points=500, dpi=30).read_bytes()
    assert a == b


def test_render_registration_on_the_lidar_pair(tmp_path, lidar_pair):
    path = render_registration(lidar_pair.source, lidar_pair.target, lidar_pair.T_target_source,
                               tmp_path / "lidar.png", max_points=3000, dpi=40)
    assert len(path.read_bytes()) > 5_000


def test_render_serialization_writes_a_png(tmp_path, lidar_pair):
    crop = lidar_pair.source[(np.abs(lidar_pair.source[:, :2]) < 8).all(axis=1)]
    path = render_serialization(crop, tmp_path / "curves.png", orders=("z", "hilbert"), grid_size=0.5,
                                max_points=800, title="paths", dpi=40)
    data = path.read_bytes()
    width, height = _png_size(data)
    assert 400 <= width <= 600 and height >= 100
    assert len(data) > 10_000
    one = render_serialization(crop, tmp_path / "z.png", orders="z", max_points=300, dpi=30)
    assert _png_size(one.read_bytes())[0] < width


@pytest.mark.parametrize(
    "kwargs, error, match",
    [({"source": np.zeros((3, 50))}, ValueError, "source must have shape.*looks transposed"),
     ({"target": np.full((10, 3), np.nan)}, ValueError, "target contains 30 NaN"),
     ({"source": np.zeros((0, 3))}, ValueError, "source has no points"),
     ({"T": 2 * np.eye(4)}, ValueError, "T must be a rigid transform"),
     ({"T_init": np.eye(3)}, ValueError, r"T_init must have shape \(4, 4\)"),
     ({"path": "out.jpg"}, ValueError, r"path must end in \.png"),
     ({"path": 7}, TypeError, "path must be a str"),
     ({"max_points": 0}, ValueError, "max_points must be >= 1"),
     ({"max_points": 2.5}, TypeError, "max_points must be an integer"),
     ({"dpi": 5}, ValueError, "dpi must be >= 10"),
     ({"title": 3}, TypeError, "title must be a str"),
     ({"random_state": "seed"}, TypeError, "random_state must be")],
)
def test_render_registration_bad_inputs(tmp_path, toy_pair, kwargs, error, match):
    source, target, T = toy_pair
    args = {"source": source, "target": target, "T": T, "path": tmp_path / "x.png", **kwargs}
    if isinstance(args["path"], str):
        args["path"] = tmp_path / args["path"]
    with pytest.raises(error, match=match):
        render_registration(args.pop("source"), args.pop("target"), args.pop("T"), args.pop("path"), **args)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "kwargs, error, match",
    [({"points": np.zeros((1, 3))}, ValueError, "at least 2 needed"),
     ({"orders": ("z", "peano")}, ValueError, "peano"),
     ({"path": "x.svg"}, ValueError, r"\.png"),
     ({"max_points": 1}, ValueError, "max_points must be >= 2"),
     ({"grid_size": -1.0}, ValueError, "grid_size")],
)
def test_render_serialization_bad_inputs(tmp_path, kwargs, error, match):
    args = {"points": np.random.default_rng(0).random((50, 3)), "path": tmp_path / "x.png", **kwargs}
    if isinstance(args["path"], str):
        args["path"] = tmp_path / args["path"]
    with pytest.raises(error, match=match):
        render_serialization(args.pop("points"), args.pop("path"), **args)
    assert list(tmp_path.iterdir()) == []


def test_import_viz_does_not_import_matplotlib():
    code = "import sys, pcreg.viz; print('matplotlib' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
