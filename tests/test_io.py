"""pcreg.io: round trips for every format, real files, the bundled pair, and a bad-input battery."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pcreg.data import load_lidar_pair, sample_path
from pcreg.io import POINT_FORMATS, read_ply, read_points, read_transform, write_points, write_transform

DATA = Path("/work/shared/data")
EXACT = [".ply", ".pcd", ".xyz", ".txt", ".pts", ".npy", ".npz", ".off"]


def _needs(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"{path} is not available on this machine")
    return path


@pytest.fixture
def cloud(rng):
    return rng.normal(scale=10.0, size=(257, 3))


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# -- round trips ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", EXACT)
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_round_trip_is_exact(tmp_path, cloud, ext, dtype):
    pts = cloud.astype(dtype)
    path = write_points(tmp_path / f"c{ext}", pts)
    assert path == tmp_path / f"c{ext}" and isinstance(path, Path)
    back = read_points(path)
    assert back.dtype == np.float64 and back.shape == pts.shape
    np.testing.assert_array_equal(back, pts.astype(np.float64))
    assert _leftovers(tmp_path) == []


def test_kitti_bin_round_trip_and_intensity(tmp_path, cloud, rng):
    pts = cloud.astype(np.float32)
    intensity = rng.random(len(pts)).astype(np.float32)
    path = write_points(tmp_path / "000000.bin", pts, attributes={"intensity": intensity})
    assert path.stat().st_size == 16 * len(pts)
    np.testing.assert_array_equal(np.fromfile(path, "<f4").reshape(-1, 4), np.column_stack([pts, intensity]))
    back, attrs = read_points(path, return_attributes=True)
    np.testing.assert_array_equal(back, pts)
    np.testing.assert_array_equal(attrs["intensity"], intensity)
    # without intensity: zeros
    _, attrs = read_points(write_points(tmp_path / "b.bin", pts), return_attributes=True)
    assert (attrs["intensity"] == 0).all()


@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_round_trip(tmp_path, rng, ext):
    pytest.importorskip("laspy")
    pts = rng.uniform(-50, 50, size=(300, 3)) + [4.5e5, 5.1e6, 120.0]  # UTM-like coordinates
    attrs = {"intensity": rng.integers(0, 60000, 300).astype(np.uint16),
             "classification": np.full(300, 2, np.uint8), "curvature": rng.random(300)}
    back, got = read_points(write_points(tmp_path / f"c{ext}", pts, attributes=attrs), return_attributes=True)
    extent = np.ptp(pts, axis=0).max()
    np.testing.assert_allclose(back, pts, rtol=0, atol=extent * 1e-8)
    for k, v in attrs.items():
        np.testing.assert_array_equal(got[k], v)
    assert "return_number" in got  # the standard LAS dimensions come along


def test_attributes_round_trip_with_names_and_dtypes(tmp_path, cloud, rng):
    n = len(cloud)
    attrs = {"intensity": rng.random(n).astype(np.float32), "label": rng.integers(0, 9, n),
             "ring": rng.integers(0, 64, n).astype(np.uint8), "valid": rng.random(n) > 0.5}
    for ext in (".ply", ".pcd"):
        back, got = read_points(write_points(tmp_path / f"a{ext}", cloud, attributes=attrs), return_attributes=True)
        np.testing.assert_array_equal(back, cloud)
        assert list(got) == list(attrs)
        np.testing.assert_array_equal(got["intensity"], attrs["intensity"])
        assert got["intensity"].dtype == np.float32 and got["ring"].dtype == np.uint8
        np.testing.assert_array_equal(got["label"], attrs["label"])  # int64 stored as int32 (PLY) / int64 (PCD)
        np.testing.assert_array_equal(got["valid"], attrs["valid"].astype(np.uint8))
    assert read_ply(tmp_path / "a.ply")["label"].dtype == np.int32
    # PCD keeps (N, k) fields with COUNT k; npz keeps everything as is
    hist = rng.random((n, 33)).astype(np.float32)
    _, got = read_points(write_points(tmp_path / "f.pcd", cloud, attributes={"fpfh": hist}), return_attributes=True)
    np.testing.assert_array_equal(got["fpfh"], hist)
    _, got = read_points(write_points(tmp_path / "f.npz", cloud, attributes={"fpfh": hist, **attrs}),
                         return_attributes=True)
    np.testing.assert_array_equal(got["fpfh"], hist)
    assert got["label"].dtype == np.int64


def test_text_attributes_become_columns(tmp_path, cloud, rng):
    normals = rng.normal(size=cloud.shape)
    path = write_points(tmp_path / "n.xyz", cloud, attributes={"nx": normals[:, 0], "ny": normals[:, 1],
                                                                 "nz": normals[:, 2]})
    assert len(path.read_text().splitlines()[0].split()) == 6
    back, got = read_points(path, return_attributes=True)
    np.testing.assert_array_equal(back, cloud)
    assert sorted(got) == ["column3", "column4", "column5"]
    np.testing.assert_array_equal(got["column4"], normals[:, 1])


def test_pts_count_line_and_csv(tmp_path, cloud):
    path = write_points(tmp_path / "c.pts", cloud)
    assert path.read_text().splitlines()[0] == str(len(cloud))
    (tmp_path / "c.txt").write_text("# x,y,z\n" + "\n".join(",".join(map(repr, map(float, p))) for p in cloud) + "\n")
    np.testing.assert_array_equal(read_points(tmp_path / "c.txt"), cloud)
    (tmp_path / "h.pts").write_text("# scanner export\n2\n1 2 3 7\n4 5 6 8\n")
    np.testing.assert_array_equal(read_points(tmp_path / "h.pts"), [[1, 2, 3], [4, 5, 6]])


def test_writes_are_atomic(tmp_path, cloud, monkeypatch):
    import pcreg.io as io

    path = write_points(tmp_path / "keep.ply", cloud)
    before = path.read_bytes()

    def boom(fh, *args):
        fh.write(b"half a file")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(io, "_write_ply", boom)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_points(path, cloud[:10])
    assert path.read_bytes() == before
    assert _leftovers(tmp_path) == []
    # missing parent folders are created
    nested = write_points(tmp_path / "a" / "b" / "c.npy", cloud)
    assert nested.is_file()


def test_overwrite_replaces_the_file(tmp_path, cloud):
    path = write_points(tmp_path / "c.pcd", cloud)
    write_points(path, cloud[:5])
    assert read_points(path).shape == (5, 3)


def test_torch_tensor_is_accepted(tmp_path, cloud):
    torch = pytest.importorskip("torch")
    path = write_points(tmp_path / "t.ply", torch.from_numpy(cloud.astype(np.float32)))
    np.testing.assert_array_equal(read_points(path, np.float32), cloud.astype(np.float32))
    T = torch.eye(4, dtype=torch.float64)
    np.testing.assert_array_equal(read_transform(write_transform(tmp_path / "T.txt", T)), np.eye(4))


def test_transform_round_trip_is_bit_exact(tmp_path):
    from pcreg.geometry import random_transform

    for seed in range(5):
        T = random_transform(seed, max_translation=1e3)
        path = write_transform(tmp_path / f"T{seed}.txt", T)
        np.testing.assert_array_equal(read_transform(path), T)
    assert len(path.read_text().splitlines()) == 4


def test_read_dtype_option(tmp_path, cloud):
    path = write_points(tmp_path / "c.npy", cloud)
    assert read_points(path, np.float32).dtype == np.float32
    with pytest.raises(TypeError, match="dtype must be a float dtype"):
        read_points(path, np.int32)


# -- PCD specifics ---------------------------------------------------------------------------------------


PCD_HEADER = """# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z intensity
SIZE 4 4 4 2
TYPE F F F U
COUNT 1 1 1 1
WIDTH 3
HEIGHT 2
VIEWPOINT 0 0 0 1 0 0 0
POINTS 6
DATA {kind}
"""


def _organised(rng):
    pts = rng.normal(size=(6, 3)).astype(np.float32)
    pts[[1, 4]] = np.nan  # missing returns of an organised cloud
    return pts, np.arange(6, dtype=np.uint16) * 100


def test_pcd_ascii_organised_with_nan(tmp_path, rng):
    pts, inten = _organised(rng)
    rows = "\n".join(" ".join([*("%.9g" % v for v in p), str(i)]) for p, i in zip(pts, inten))
    path = tmp_path / "o.pcd"
    path.write_text(PCD_HEADER.format(kind="ascii") + rows + "\n")
    back, attrs = read_points(path, return_attributes=True)
    assert back.shape == (6, 3) and np.isnan(back[[1, 4]]).all()  # faithful by default
    np.testing.assert_array_equal(back, pts.astype(np.float64))
    assert attrs["intensity"].dtype == np.uint16
    kept, attrs = read_points(path, return_attributes=True, drop_nonfinite=True)
    np.testing.assert_array_equal(kept, pts[[0, 2, 3, 5]])
    np.testing.assert_array_equal(attrs["intensity"], inten[[0, 2, 3, 5]])


def _pcd_binary_table(pts, inten):
    table = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<u2")])
    table["x"], table["y"], table["z"], table["intensity"] = pts[:, 0], pts[:, 1], pts[:, 2], inten
    return table


def _lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (an encoder the reader has never seen)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def test_pcd_binary_and_binary_compressed(tmp_path, rng):
    pts, inten = _organised(rng)
    table = _pcd_binary_table(pts, inten)
    (tmp_path / "b.pcd").write_bytes(PCD_HEADER.format(kind="binary").encode() + table.tobytes())
    soa = b"".join(table[name].tobytes() for name in table.dtype.names)  # field by field
    packed = _lzf_literals(soa)
    (tmp_path / "c.pcd").write_bytes(PCD_HEADER.format(kind="binary_compressed").encode()
                                     + struct.pack("<II", len(packed), len(soa)) + packed)
    for name in ("b.pcd", "c.pcd"):
        back, attrs = read_points(tmp_path / name, return_attributes=True)
        np.testing.assert_array_equal(back, pts.astype(np.float64))
        np.testing.assert_array_equal(attrs["intensity"], inten)


def test_lzf_back_references():
    from pcreg.io import _lzf_decompress

    # literal "ab", then a back-reference of length 6 at distance 2 (overlapping copy)
    assert _lzf_decompress(bytes([1]) + b"ab" + bytes([(4 << 5) | 0, 1]), 8) == b"abababab"
    # long form: length 7 + 3 + 2 = 12 at distance 3
    assert _lzf_decompress(bytes([2]) + b"xyz" + bytes([0xE0, 3, 2]), 15) == b"xyz" * 5
    with pytest.raises(ValueError, match="before the start"):
        _lzf_decompress(bytes([0x20, 5]), 3)


def test_pcd_written_by_open3d(tmp_path, rng):
    o3d = pytest.importorskip("open3d")
    pts = rng.normal(size=(500, 3)).astype(np.float32).astype(np.float64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    for compressed in (False, True):
        path = str(tmp_path / f"o3d_{compressed}.pcd")
        o3d.io.write_point_cloud(path, pc, write_ascii=False, compressed=compressed)
        np.testing.assert_array_equal(read_points(path), pts)
    ours = write_points(tmp_path / "ours.pcd", pts.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(o3d.io.read_point_cloud(str(ours)).points), pts)


# -- real files ------------------------------------------------------------------------------------------


def test_bundled_lidar_pair_reads_and_round_trips(tmp_path):
    pair = load_lidar_pair()
    src, attrs = read_points(sample_path("lidar_pair", "source.ply"), return_attributes=True)
    np.testing.assert_array_equal(src, pair.source)
    np.testing.assert_array_equal(attrs["scalar_intensity"], pair.extras["source_intensity"])
    for ext in (".pcd", ".bin", ".npz"):
        path = write_points(tmp_path / f"s{ext}", src.astype(np.float32),
                            attributes={"intensity": attrs["scalar_intensity"]})
        back, got = read_points(path, return_attributes=True)
        np.testing.assert_array_equal(back, pair.source)
        np.testing.assert_array_equal(got["intensity"], attrs["scalar_intensity"])
    T = read_transform(write_transform(tmp_path / "T.txt", pair.T_target_source))
    np.testing.assert_array_equal(T, pair.T_target_source)


@pytest.mark.parametrize(
    "rel, n, attrs",
    [("objects/kitten.xyz", 5210, ["column3", "column4", "column5"]),
     ("objects/hippo1.ply", 6104, ["nx", "ny", "nz"]),
     ("objects/hippo2.ply", 4387, ["nx", "ny", "nz"]),
     ("objects/StanfordBunny.ply", 50000, []),
     ("objects/armadillo.off", 26002, []),
     ("objects/ChineseDragon-10kv.off", 10000, []),
     ("outdoor/building.ply", 100000, ["nx", "ny", "nz", "segment_index"]),
     ("outdoor/autzen_trim_xyz.npy", 110000, [])],
)
def test_real_files(rel, n, attrs):
    path = _needs(DATA / rel)
    pts, got = read_points(path, return_attributes=True)
    assert pts.shape == (n, 3) and np.isfinite(pts).all()
    assert sorted(got) == attrs
    assert np.ptp(pts, axis=0).min() > 0


def test_real_file_values(tmp_path):
    kitten = _needs(DATA / "objects/kitten.xyz")
    first = [float(v) for v in kitten.read_text().splitlines()[0].split()[:3]]
    np.testing.assert_array_equal(read_points(kitten)[0], first)
    armadillo = _needs(DATA / "objects/armadillo.off")
    np.testing.assert_array_equal(read_points(armadillo)[0], [-52.9283, 67.3194, -57.6314])
    autzen = np.load(_needs(DATA / "outdoor/autzen_trim_xyz.npy"))
    np.testing.assert_array_equal(read_points(DATA / "outdoor/autzen_trim_xyz.npy"), autzen)
    # a real cloud through every exact format
    pts = read_points(_needs(DATA / "objects/hippo1.ply"))
    for ext in EXACT:
        np.testing.assert_array_equal(read_points(write_points(tmp_path / f"h{ext}", pts)), pts)


# -- bad inputs ------------------------------------------------------------------------------------------


def test_missing_file_and_bad_path_types(tmp_path):
    with pytest.raises(FileNotFoundError, match="path .*missing.pcd.* does not exist"):
        read_points(tmp_path / "missing.pcd")
    with pytest.raises(TypeError, match="path must be a str or os.PathLike, got int"):
        read_points(3)
    with pytest.raises(TypeError, match="path must be a str"):
        write_points(None, np.zeros((2, 3)))
    with pytest.raises(TypeError, match="path must be a str"):
        write_transform(1.5, np.eye(4))
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(IsADirectoryError, match="is a folder"):
        write_points(tmp_path / "dir.ply", np.zeros((2, 3)))


def test_unknown_extension_lists_supported(tmp_path):
    (tmp_path / "c.obj").write_text("v 1 2 3\n")
    for call in (lambda: read_points(tmp_path / "c.obj"), lambda: write_points(tmp_path / "c.obj", np.zeros((2, 3))),
                 lambda: write_points(tmp_path / "noext", np.zeros((2, 3)))):
        with pytest.raises(ValueError, match=r"unknown point cloud extension .*supported: \.ply, \.pcd"):
            call()
    assert not (tmp_path / "noext").exists()


@pytest.mark.parametrize("ext", sorted(POINT_FORMATS))
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"empty{ext}"
    path.write_bytes(b"")
    with pytest.raises(ValueError, match="is empty"):
        read_points(path)


def test_empty_transform_file(tmp_path):
    (tmp_path / "T.txt").write_bytes(b"")
    with pytest.raises(ValueError, match="is empty"):
        read_transform(tmp_path / "T.txt")


@pytest.mark.parametrize(
    "name, content, match",
    [
        ("trunc.bin", b"\x00" * 30, "not a whole number of KITTI rows"),
        ("nodata.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n", "no DATA line"),
        ("fields.pcd", b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "3 FIELDS but 2 SIZE"),
        ("noxyz.pcd", b"FIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "lack the properties"),
        ("type.pcd", b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n", "unsupported PCD field"),
        ("rows.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nPOINTS 3\nDATA ascii\n1 2 3\n4 5 6\n", r"expected 3 points of 3 values"),
        ("binary.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nPOINTS 3\nDATA binary\n" + b"\x00" * 20, "truncated binary PCD"),
        ("comp.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA binary_compressed\n"
         + struct.pack("<II", 3, 12) + b"\x05ab", "corrupt binary_compressed PCD"),
        ("kind.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA zip\n", "unknown PCD DATA kind"),
        ("ragged.xyz", b"1 2 3\n4 5\n", "malformed text point data"),
        ("two.xyz", b"1 2\n3 4\n", "has 2 column"),
        ("words.xyz", b"x y z\n1 2 3\n", "malformed text point data"),
        ("garbage.npy", b"this is not numpy", "not a readable .npy"),
        ("garbage.npz", b"PK this is not a zip", "not a readable .npz"),
        ("mesh.off", b"OFF\n4 1 0\n0 0 0\n1 0 0\n", "truncated OFF"),
        ("notoff.off", b"PLY\n1 2 3\n", "not an OFF file"),
        ("trunc.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\n"
         b"property float y\nproperty float z\nend_header\n" + b"\x00" * 50, "truncated PLY"),
        ("novert.ply", b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no vertex element"),
        ("zero.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n", "holds no points"),
    ],
)
def test_corrupt_files(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=match):
        read_points(path)


def test_npy_and_npz_shapes(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((3, 2)))
    with pytest.raises(ValueError, match="looks transposed"):
        read_points(tmp_path / "t.npy")
    np.savez(tmp_path / "two.npz", a=np.zeros((5, 3)), b=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="no 'points' array"):
        read_points(tmp_path / "two.npz")
    np.savez(tmp_path / "one.npz", xyz=np.ones((5, 3)))
    assert read_points(tmp_path / "one.npz").shape == (5, 3)
    rec = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("t", "f8")])
    np.save(tmp_path / "rec.npy", rec)
    pts, attrs = read_points(tmp_path / "rec.npy", return_attributes=True)
    assert pts.shape == (4, 3) and list(attrs) == ["t"]


def test_nonfinite_everywhere_can_be_dropped_only_if_something_is_left(tmp_path):
    (tmp_path / "nan.xyz").write_text("nan 1 2\n3 4 inf\n")
    assert np.isnan(read_points(tmp_path / "nan.xyz")).any()
    with pytest.raises(ValueError, match="no points with finite coordinates"):
        read_points(tmp_path / "nan.xyz", drop_nonfinite=True)


@pytest.mark.parametrize(
    "points, match",
    [(np.zeros((3, 10)), "looks transposed"), (np.zeros((0, 3)), "no points"),
     (np.array([[0.0, np.nan, 1.0]] * 4), "NaN or infinite"), (np.full((2, 3), np.inf), "NaN or infinite"),
     (np.zeros(3), r"points\[None, :\]")],
)
def test_write_rejects_bad_points(tmp_path, points, match):
    with pytest.raises(ValueError, match=match):
        write_points(tmp_path / "bad.ply", points)
    assert list(tmp_path.iterdir()) == []


def test_write_rejects_bad_points_types(tmp_path):
    with pytest.raises(TypeError, match="points must hold numbers"):
        write_points(tmp_path / "bad.ply", [["a", "b", "c"]])


@pytest.mark.parametrize(
    "ext, attributes, error, match",
    [(".ply", {"i": np.zeros(3)}, ValueError, r"one value per point \(4\)"),
     (".ply", {"n": np.zeros((4, 3))}, ValueError, "one column per attribute"),
     (".npy", {"i": np.zeros(4)}, ValueError, "cannot be stored in a .npy"),
     (".off", {"i": np.zeros(4)}, ValueError, "cannot be stored in a .off"),
     (".bin", {"ring": np.zeros(4)}, ValueError, "stores only the attribute 'intensity'"),
     (".ply", {"x": np.zeros(4)}, ValueError, "reserved for the coordinates"),
     (".npz", {"points": np.zeros(4)}, ValueError, "reserved"),
     (".pcd", {"two words": np.zeros(4)}, ValueError, "must be identifiers"),
     (".ply", {"big": np.full(4, 2**40)}, ValueError, "do not fit in int32"),
     (".ply", {"s": np.array(["a"] * 4)}, TypeError, "must hold numbers"),
     (".ply", [np.zeros(4)], TypeError, "attributes must be a dict")],
)
def test_write_rejects_bad_attributes(tmp_path, ext, attributes, error, match):
    with pytest.raises(error, match=match):
        write_points(tmp_path / f"bad{ext}", np.zeros((4, 3)), attributes=attributes)
    assert list(tmp_path.iterdir()) == []


def test_write_transform_rejects_non_rigid(tmp_path):
    for T, match in ((np.diag([2.0, 2.0, 2.0, 1.0]), "not orthonormal"), (np.eye(3), r"shape \(4, 4\)"),
                     (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection")):
        with pytest.raises(ValueError, match=match):
            write_transform(tmp_path / "T.txt", T)
    assert list(tmp_path.iterdir()) == []


def test_las_without_laspy_says_how_to_install(tmp_path, monkeypatch):
    las = tmp_path / "c.las"
    las.write_bytes(b"LASF" + b"\x00" * 300)
    monkeypatch.setitem(sys.modules, "laspy", None)
    with pytest.raises(ImportError, match=r"pip install 'pcreg\[las\]'"):
        read_points(las)
    with pytest.raises(ImportError, match=r"pcreg\[las\]"):
        write_points(tmp_path / "new.laz", np.zeros((2, 3)))
    assert not (tmp_path / "new.laz").exists()


def test_corrupt_las(tmp_path):
    pytest.importorskip("laspy")
    (tmp_path / "c.las").write_bytes(b"LASF" + b"\x00" * 100)
    with pytest.raises(ValueError, match="not a readable LAS"):
        read_points(tmp_path / "c.las")


def test_import_io_is_light():
    code = ("import sys, pcreg.io; print(*[m in sys.modules for m in "
            "('torch', 'open3d', 'matplotlib', 'laspy', 'numba')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False"] * 5
