import numpy as np
import pytest
import torch

from pcreg.validation import (
    check_array,
    check_bool,
    check_correspondences,
    check_grid,
    check_lengths,
    check_option,
    check_points,
    check_random_state,
    check_same_device,
    check_scalar,
    check_transform,
    check_weights,
)


@pytest.mark.parametrize(
    "bad, exc, match",
    [
        (np.zeros((3, 7)), ValueError, r"got \(3, 7\); it looks transposed: pass pts\.T"),
        (np.zeros((0, 3)), ValueError, "pts has no points; at least 1 needed"),
        (np.zeros((2, 3)), ValueError, "only 2 point"),
        (np.array([[0.0, 0, 0], [1, np.inf, 0], [np.nan, 0, 0]]), ValueError, r"2 NaN or infinite value\(s\) \(first in row 1\)"),
        (np.zeros((4, 3), dtype=complex), TypeError, "real-valued"),
        (np.array([["a", "b", "c"]]), TypeError, "must hold numbers"),
        ("points.ply", TypeError, "numpy array or a torch tensor, got str"),
        (None, TypeError, "got NoneType"),
        (np.zeros(3), ValueError, r"for a single point pass pts\[None, :\]"),
        (torch.zeros(3, 9), ValueError, "looks transposed"),
        (torch.tensor([[0.0, float("nan"), 0.0]] * 3), ValueError, "NaN"),
    ],
)
def test_check_points_messages(bad, exc, match):
    with pytest.raises(exc, match=match):
        check_points(bad, "pts", min_points=3 if isinstance(bad, np.ndarray) and bad.shape == (2, 3) else 1)


def test_check_points_kinds():
    assert check_points([[0, 0, 0]]).dtype == np.float64
    t = torch.zeros(5, 3, dtype=torch.float32)
    assert check_points(t) is t
    assert check_points(np.zeros((2, 4, 3)), batched=True).shape == (2, 4, 3)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        check_points(np.zeros((4, 3)), batched=True)
    assert check_points(np.zeros((4, 3), np.float32), dtype=None).dtype == np.float32


def test_check_grid():
    assert check_grid(np.array([[0, 1, 2]], dtype=np.int32), 2).dtype == np.int64
    with pytest.raises(TypeError, match="grid must be an integer array"):
        check_grid(np.zeros((2, 3)), 4)
    with pytest.raises(ValueError, match="non-negative"):
        check_grid(np.array([[0, -1, 0]]), 4)
    with pytest.raises(ValueError, match="increase depth to at least 5"):
        check_grid(np.array([[0, 16, 0]]), 4)
    assert check_grid(torch.tensor([[1, 2, 3]]), 4).tolist() == [[1, 2, 3]]


def test_check_transform():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    assert check_transform(T, "init") is not None
    with pytest.raises(ValueError, match=r"init must have shape \(4, 4\).*pad a 3x4"):
        check_transform(np.eye(4)[:3], "init")
    with pytest.raises(ValueError, match="reflection"):
        check_transform(np.diag([1.0, 1, -1, 1]), "init")
    with pytest.raises(ValueError, match="not orthonormal"):
        check_transform(np.diag([2.0, 1, 1, 1]), "init")
    bad_row = np.eye(4)
    bad_row[3, 0] = 1
    with pytest.raises(ValueError, match="last row"):
        check_transform(bad_row, "init")
    with pytest.raises(ValueError, match=r"Ts\[1\]"):
        check_transform(np.stack([np.eye(4), 2 * np.eye(4)]), "Ts", batched=True)


def test_small_validators():
    assert check_lengths([2, 3], 5).tolist() == [2, 3]
    with pytest.raises(ValueError, match="lengths must sum to the number of packed points"):
        check_lengths([2, 2], 5)
    with pytest.raises(ValueError, match="positive"):
        check_lengths([0, 5], 5)
    with pytest.raises(ValueError, match="weights must be non-negative"):
        check_weights([1.0, -1.0], 2)
    with pytest.raises(ValueError, match="one entry per point"):
        check_weights([1.0], 2)
    with pytest.raises(ValueError, match=r"correspondences\[:, 1\] indexes the target cloud of 3 points"):
        check_correspondences([[0, 5]], 4, 3)
    with pytest.raises(ValueError, match="looks transposed"):
        check_correspondences(np.zeros((2, 5), int), 4, 3)
    with pytest.raises(TypeError, match="radius must be a real number"):
        check_scalar("1", "radius")
    with pytest.raises(TypeError, match="k must be an integer"):
        check_scalar(True, "k", kind=int)
    with pytest.raises(ValueError, match="radius must be > 0"):
        check_scalar(0.0, "radius", min=0, include_min=False)
    assert check_scalar(np.float32(2.5), "radius") == 2.5
    with pytest.raises(ValueError, match="method must be one of 'a', 'b'; got 'c'"):
        check_option("c", "method", ["a", "b"])
    with pytest.raises(ValueError, match="ndim"):
        check_array(np.zeros((2, 2)), "ndim", ndim=1)


@pytest.mark.parametrize("flag", [True, False, np.bool_(True), np.bool_(False)])
def test_check_bool_accepts_flags_and_returns_python_bools(flag):
    out = check_bool(flag, "mutual")
    assert out is bool(flag)


@pytest.mark.parametrize("bad", [0, 1, "yes", None, np.array([True, False])])
def test_check_bool_rejects_everything_else_naming_the_argument(bad):
    with pytest.raises(TypeError, match="mutual must be True or False, got"):
        check_bool(bad, "mutual")


def test_check_random_state_is_local_and_deterministic():
    state = np.random.get_state()
    a = check_random_state(3).integers(0, 1000, 5)
    b = check_random_state(3).integers(0, 1000, 5)
    assert a.tolist() == b.tolist()
    assert np.all(np.random.get_state()[1] == state[1])
    g = np.random.default_rng(1)
    assert check_random_state(g) is g
    with pytest.raises(TypeError, match="random_state must be None"):
        check_random_state("seed")
    with pytest.raises(ValueError, match="non-negative"):
        check_random_state(-1)


def test_check_same_device():
    check_same_device(a=torch.zeros(1), b=np.zeros(1), c=None)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="one device"):
            check_same_device(a=torch.zeros(1), b=torch.zeros(1, device="cuda"))


def test_array_kind_of_takes_the_first_tensor():
    from pcreg._array import ArrayKind

    assert ArrayKind.of(np.zeros(3), None) == ArrayKind()
    assert ArrayKind.of(None, np.zeros(3), torch.zeros(3)) == ArrayKind(torch=True, device=torch.device("cpu"))
    assert isinstance(ArrayKind.of(torch.zeros(1)).wrap(np.ones(2)), torch.Tensor)
