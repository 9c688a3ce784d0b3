import numpy as np
import pytest

from pcreg.data import RegistrationPair, load_lidar_pair, sample_path
from pcreg.io import read_ply, read_points, read_transform


def test_lidar_pair_loads_with_ground_truth(lidar_pair):
    assert lidar_pair.source.shape == (69792, 3)
    assert lidar_pair.target.shape == (69088, 3)
    assert lidar_pair.source.dtype == np.float64
    T = lidar_pair.T_target_source
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
    assert 0.4 < np.linalg.norm(T[:3, 3]) < 0.6
    assert lidar_pair.extras["source_intensity"].shape == (69792,)


def test_license_notice_is_shipped():
    text = sample_path("lidar_pair", "LICENSE").read_text()
    assert "MIT License" in text and "Kenji Koide" in text


def test_unknown_sample_names_valid_ones():
    with pytest.raises(ValueError, match="sample must be one of 'lidar_pair'"):
        sample_path("kitti", "x.ply")


def test_ascii_and_big_endian_ply_round_trip(tmp_path, rng):
    pts = rng.normal(size=(20, 3)).astype(np.float32)
    header = "ply\nformat {fmt} 1.0\nelement vertex 20\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (tmp_path / "a.ply").write_text(header.format(fmt="ascii") + "\n".join(" ".join(map(repr, map(float, p))) for p in pts) + "\n")
    (tmp_path / "b.ply").write_bytes(header.format(fmt="binary_big_endian").encode() + pts.astype(">f4").tobytes())
    for name in ("a.ply", "b.ply"):
        np.testing.assert_allclose(read_points(tmp_path / name), pts, rtol=1e-6)


@pytest.mark.parametrize(
    "content, match",
    [(b"", "not a PLY file"), (b"ply\nformat ascii 1.0\n", "no end_header"),
     (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00",
      "truncated")],
)
def test_corrupt_ply_files_raise(tmp_path, content, match):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=match):
        read_ply(path)


def test_io_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_points(tmp_path / "missing.ply")
    (tmp_path / "x.abc").write_text("1 2 3")
    with pytest.raises(ValueError, match="unknown point cloud extension"):
        read_points(tmp_path / "x.abc")
    (tmp_path / "T.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(ValueError, match=r"shape \(4, 4\)"):
        read_transform(tmp_path / "T.txt")
    with pytest.raises(TypeError, match="path must be a str"):
        read_points(42)


def test_registration_pair_validates():
    with pytest.raises(ValueError, match="source must have shape"):
        RegistrationPair(np.zeros((3, 10)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="T_target_source"):
        RegistrationPair(np.zeros((10, 3)), np.zeros((10, 3)), 2 * np.eye(4))
    pair = RegistrationPair(np.zeros((10, 3)), np.ones((5, 3)), np.eye(4), name="toy")
    assert pair.name == "toy" and pair.target.shape == (5, 3)


def test_import_pcreg_is_light():
    import subprocess
    import sys

    code = "import sys, pcreg; pcreg.data.load_lidar_pair(); print('torch' in sys.modules, 'numba' in sys.modules, 'open3d' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False"]
