"""gt.log / gt.info readers on small files written here, and their use with the 3DMatch metrics."""

import numpy as np
import pytest

from pcreg.metrics import read_gt_info, read_gt_log, registration_recall, rmse_3dmatch

from ._helpers import make_T, rot_z

T_02 = make_T(rot_z(30), (0.5, -0.25, 1.0))
T_13 = make_T(rot_z(-90), (0.0, 0.0, 0.0))
INFO_02 = np.diag([5000.0, 5000.0, 5000.0, 900.0, 800.0, 700.0])
INFO_02[0, 4] = INFO_02[4, 0] = -12.5
INFO_13 = np.diag([5000.0] * 6)


def _block(i, j, n, M, sep="\t"):
    rows = "\n".join(sep.join(f"{v:.10e}" if sep == " " else f" {v:.8f}" for v in r) for r in M)
    return f"{i}\t{j}\t{n}\n{rows}\n"


def test_read_gt_log(tmp_path):
    p = tmp_path / "gt.log"
    p.write_text(_block(0, 2, 4, T_02) + "\n" + _block(1, 3, 4, T_13, sep=" "))
    gt = read_gt_log(p)
    assert list(gt) == [(0, 2), (1, 3)]
    np.testing.assert_allclose(gt[(0, 2)], T_02, atol=1e-8)
    np.testing.assert_allclose(gt[(1, 3)], T_13, atol=1e-12)
    assert gt[(0, 2)].dtype == np.float64 and gt[(0, 2)].shape == (4, 4)
    assert read_gt_log(str(p)).keys() == gt.keys()


def test_read_gt_info_and_score(tmp_path):
    log, info = tmp_path / "gt.log", tmp_path / "gt.info"
    log.write_text(_block(0, 2, 4, T_02) + _block(1, 3, 4, T_13))
    info.write_text(_block(0, 2, 4, INFO_02) + _block(1, 3, 4, INFO_13))
    gt, infos = read_gt_log(log), read_gt_info(info)
    assert list(infos) == [(0, 2), (1, 3)]
    np.testing.assert_allclose(infos[(0, 2)], INFO_02)
    pairs = list(gt)
    T_gt = np.stack([gt[k] for k in pairs])
    S = np.stack([infos[k] for k in pairs])
    # estimates off by 0.1 m and 0.3 m in z: RMSE 0.1 and 0.3 -> 1 of 2 registered
    T_est = T_gt @ np.stack([make_T(t=(0, 0, 0.1)), make_T(t=(0, 0, 0.3))])
    np.testing.assert_allclose(rmse_3dmatch(T_est, T_gt, S), [0.1, 0.3], atol=1e-9)
    assert registration_recall(T_est, T_gt, "3dmatch", infos=S) == 0.5


def test_empty_file_gives_empty_dict(tmp_path):
    p = tmp_path / "gt.log"
    p.write_text("\n")
    assert read_gt_log(p) == {}


@pytest.mark.parametrize(
    "text, match",
    [
        ("0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"gt.log:1: expected a block header 'i j n'"),
        ("0 1 a\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"gt.log:1: block header must be 3 integers"),
        ("0 1 3\n1 0 0 0\n0 1 0 0\n0 0 1 0\n", r"gt.log:1: block \(0, 1\) is truncated"),
        ("0 1 3\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", r"gt.log:3: row 1 of block \(0, 1\) must hold 4 numbers, got 3"),
        ("0 1 3\n1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n", r"gt.log:3: row 1 of block \(0, 1\) holds a non-number"),
        ("0 1 3\n1 0 0 0\n0 1 nan 0\n0 0 1 0\n0 0 0 1\n", r"gt.log:1: block \(0, 1\) contains NaN"),
        ("0 1 3\n" + "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n" * 1 + "0 1 3\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
         r"gt.log:6: pair \(0, 1\) appears twice"),
    ],
)
def test_malformed_gt_log(tmp_path, text, match):
    p = tmp_path / "gt.log"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_gt_log(p)


def test_gt_info_rows_must_have_six_numbers(tmp_path):
    p = tmp_path / "gt.info"
    p.write_text(_block(0, 2, 4, T_02) + _block(1, 3, 4, T_13))  # gt.log blocks are not gt.info blocks
    with pytest.raises(ValueError, match=r"gt.info:2: row 0 of block \(0, 2\) must hold 6 numbers, got 4"):
        read_gt_info(p)


def test_reader_path_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"is not a file; expected a 3DMatch gt.log file"):
        read_gt_log(tmp_path / "missing.log")
    with pytest.raises(TypeError, match=r"path must be a str or os.PathLike, got int"):
        read_gt_info(3)
