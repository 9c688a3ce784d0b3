"""Pose errors against hand-computed values, batching, array kinds and bad inputs."""

import numpy as np
import pytest

from pcreg.metrics import rmse, rmse_3dmatch, rotation_error, translation_error
from pcreg.geometry import _rotation_to_quaternion_impl as rotation_to_quaternion  # the core rmse_3dmatch uses

from ._helpers import make_T, rot_x, rot_z


# ---------------------------------------------------------------- rotation_error


def test_rre_rotation_about_z_by_30_degrees_is_30():
    assert rotation_error(rot_z(30), np.eye(3)) == pytest.approx(30.0, abs=1e-9)
    assert rotation_error(np.eye(3), rot_z(30)) == pytest.approx(30.0, abs=1e-9)


def test_rre_is_the_relative_angle_and_accepts_transforms():
    # R_est = Rz(70), R_gt = Rz(25): relative rotation 45 degrees, whatever the translations
    e = rotation_error(make_T(rot_z(70), (1, 2, 3)), make_T(rot_z(25), (-4, 0, 9)))
    assert e == pytest.approx(45.0, abs=1e-9)
    # mixed (3, 3) and (4, 4)
    assert rotation_error(rot_x(10), make_T(rot_x(-20))) == pytest.approx(30.0, abs=1e-9)


def test_rre_half_turn_and_identity():
    assert rotation_error(rot_z(180), np.eye(3)) == pytest.approx(180.0)
    assert rotation_error(np.eye(4), np.eye(4)) == 0.0


def test_rre_batched_returns_float64_array_and_broadcasts():
    R_est = np.stack([rot_z(a) for a in (0, 10, 90, 135)])
    out = rotation_error(R_est, np.eye(3))
    assert isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == (4,)
    np.testing.assert_allclose(out, [0, 10, 90, 135], atol=1e-9)
    # the arccos form (as CAST computes it) resolves angles down to about 1e-6 degree
    np.testing.assert_allclose(rotation_error(R_est, R_est), 0.0, atol=1e-5)
    assert isinstance(rotation_error(rot_z(5), np.eye(3)), float)


def test_rre_matches_the_angle_of_random_relative_rotations():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    A = Rotation.random(50, random_state=rng)
    B = Rotation.random(50, random_state=rng)
    expected = np.degrees((A.inv() * B).magnitude())
    np.testing.assert_allclose(rotation_error(A.as_matrix(), B.as_matrix()), expected, atol=1e-6)


def test_rre_torch_input_gives_numpy_float64():
    torch = pytest.importorskip("torch")
    R = torch.tensor(np.stack([rot_z(30), rot_z(60)]), dtype=torch.float32)
    out = rotation_error(R, torch.eye(3))
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(out, [30, 60], atol=1e-3)
    assert isinstance(rotation_error(R[0], torch.eye(3)), float)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.eye(3) * 2.0, r"R_est must be a rotation matrix .*not orthonormal"),
        (np.diag([1.0, 1.0, -1.0]), r"R_est .*reflection"),
        (np.eye(2), r"R_est must be a rotation \(3, 3\) or a transform \(4, 4\)"),
        (np.full((3, 3), np.nan), r"R_est contains 9 NaN"),
        (np.zeros((0, 3, 3)), r"R_est holds no rotations"),
        ("eye", r"R_est must hold numbers|R_est must be"),
    ],
)
def test_rre_bad_inputs(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        rotation_error(bad, np.eye(3))


def test_rre_batch_length_mismatch():
    with pytest.raises(ValueError, match=r"same length, got R_est holds 3, R_gt holds 2"):
        rotation_error(np.stack([np.eye(3)] * 3), np.stack([np.eye(3)] * 2))


# ---------------------------------------------------------------- translation_error


def test_rte_hand_values():
    assert translation_error(make_T(t=(3, 4, 0)), np.eye(4)) == 5.0
    T_est = np.stack([make_T(rot_z(40), (1, 1, 1)), make_T(t=(0, 0, 2))])
    T_gt = np.stack([make_T(t=(1, 1, 3)), make_T(rot_x(5), (0, 0, 0))])
    np.testing.assert_allclose(translation_error(T_est, T_gt), [2.0, 2.0])


def test_rte_bad_inputs():
    T = make_T(t=(1, 2, 3))
    with pytest.raises(ValueError, match=r"T_est has its translation in the last row.*looks transposed: pass T_est.T"):
        translation_error(T.T, np.eye(4))
    with pytest.raises(ValueError, match=r"T_gt must have shape \(4, 4\) or \(B, 4, 4\), got \(3, 4\); pad"):
        translation_error(T, T[:3])
    scaled = T.copy()
    scaled[:3, :3] *= 1.5
    with pytest.raises(ValueError, match=r"T_est must be a rigid transform"):
        translation_error(scaled, np.eye(4))
    bad = np.stack([T, T])
    bad[1, 0, 3] = np.inf
    with pytest.raises(ValueError, match=r"T_est contains 1 NaN or infinite value\(s\) \(first in T_est\[1\]\)"):
        translation_error(bad, np.eye(4))
    with pytest.raises(ValueError, match=r"T_est\[1\] has its translation in the last row"):
        translation_error(np.stack([T, T.T]), np.eye(4))


# ---------------------------------------------------------------- rmse


def test_rmse_hand_values():
    src = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0]])
    # pure translation error of 0.3: every point off by 0.3
    assert rmse(src, make_T(t=(0.3, 0, 0)), np.eye(4)) == pytest.approx(0.3)
    # 90 deg about z vs identity: (1,0,0)->(0,1,0) off by sqrt2, (0,1,0) off by sqrt2, origin 0
    # RMSE = sqrt((2 + 2 + 0) / 3)
    assert rmse(src, make_T(rot_z(90)), np.eye(4)) == pytest.approx(np.sqrt(4 / 3))


def test_rmse_batched_clouds_and_transforms():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(3, 20, 3))
    T_gt = np.stack([make_T(rot_z(10 * k), (k, 0, 0)) for k in range(3)])
    T_est = T_gt.copy()
    T_est[:, 2, 3] += [0.0, 0.1, 0.2]
    np.testing.assert_allclose(rmse(src, T_est, T_gt), [0.0, 0.1, 0.2], atol=1e-12)
    # one cloud broadcast against many transforms
    np.testing.assert_allclose(rmse(src[0], T_est, T_gt), [0.0, 0.1, 0.2], atol=1e-12)


def test_rmse_bad_inputs():
    with pytest.raises(ValueError, match=r"source must have shape .*looks transposed"):
        rmse(np.zeros((3, 10)), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match=r"source has no points"):
        rmse(np.zeros((0, 3)), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match=r"same length"):
        rmse(np.zeros((2, 5, 3)), np.stack([np.eye(4)] * 3), np.eye(4))


# ---------------------------------------------------------------- quaternion helper


def test_quaternion_helper_matches_scipy_canonical():
    from scipy.spatial.transform import Rotation

    R = Rotation.random(2000, random_state=3)
    q = rotation_to_quaternion(R.as_matrix())
    ref = R.as_quat(canonical=True)[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(q, ref, atol=1e-12)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(rotation_to_quaternion(np.diag([-1.0, 1.0, -1.0])[None]), [[0, 0, 1, 0]], atol=0)


# ---------------------------------------------------------------- rmse_3dmatch

# info with a translation/rotation cross term between t_x and q_z
INFO = np.diag([100.0, 100.0, 100.0, 40.0, 40.0, 400.0])
INFO[0, 5] = INFO[5, 0] = 50.0


def test_rmse_3dmatch_hand_computed():
    # Delta T: t = (0.1, 0, 0), rotation 60 deg about z -> q = (cos30, 0, 0, sin30), q_z = 0.5
    # e = [0.1, 0, 0, 0, 0, 0.5]; e^T S e = 100*0.01 + 400*0.25 + 2*50*0.1*0.5 = 1 + 100 + 5 = 106
    T = make_T(rot_z(60), (0.1, 0, 0))
    assert rmse_3dmatch(T, np.eye(4), INFO) == pytest.approx(np.sqrt(106 / 100))
    # the same residual motion composed with a non-trivial ground truth: Delta T = T_gt^-1 T_est
    T_gt = make_T(rot_x(33) @ rot_z(-70), (2.0, -1.0, 0.5))
    assert rmse_3dmatch(T_gt @ T, T_gt, INFO) == pytest.approx(np.sqrt(106 / 100))
    # translation only, diagonal info: sqrt(|dt|^2)
    assert rmse_3dmatch(make_T(t=(0.3, 0, 0.4)), np.eye(4), np.diag([5.0] * 6)) == pytest.approx(0.5)


def test_rmse_3dmatch_depends_on_the_quaternion_sign_and_uses_w_nonnegative():
    # with q -> -q the cross term flips: 1 + 100 - 5 = 96. pcreg takes w >= 0 (nibabel / Predator).
    e_pos = np.array([0.1, 0, 0, 0, 0, 0.5])
    e_neg = np.array([0.1, 0, 0, 0, 0, -0.5])
    assert e_pos @ INFO @ e_pos != e_neg @ INFO @ e_neg
    T = make_T(rot_z(60), (0.1, 0, 0))
    assert rmse_3dmatch(T, np.eye(4), INFO) != pytest.approx(np.sqrt(0.96))
    # a 300 deg turn about z is the same rotation as -60 deg: q = (cos150, 0, 0, sin150) ~ (cos30, 0, 0, -sin30)
    T2 = make_T(rot_z(-60), (0.1, 0, 0))
    assert rmse_3dmatch(T2, np.eye(4), INFO) == pytest.approx(np.sqrt(0.96))


def _cast_style_rmse(T_est, T_gt, info):
    """Reference in the style of CAST's evaluator: scipy quaternion, no sign canonicalisation."""
    from scipy.spatial.transform import Rotation

    dT = np.linalg.inv(T_gt) @ T_est
    q = Rotation.from_matrix(dT[:3, :3]).as_quat()  # (x, y, z, w)
    e = np.concatenate([dT[:3, 3], q[:3]])
    return float(np.sqrt(e @ info @ e / info[0, 0]))


def _random_info(rng):
    pts = rng.normal(size=(200, 3))
    J = np.zeros((200, 3, 6))
    J[:, :, :3] = np.eye(3)
    for k, p in enumerate(pts):  # d(R p + t) / d(q_xyz) ~ -2 [p]x at the identity
        J[k, :, 3:] = -2.0 * np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
    return np.einsum("kij,kil->jl", J, J)


def test_rmse_3dmatch_agrees_with_cast_style_reference_below_90_degrees():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    for _ in range(30):
        info = _random_info(rng)
        T_gt = make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
        axis = rng.normal(size=3)
        angle = rng.uniform(0, 85)
        dR = Rotation.from_rotvec(np.radians(angle) * axis / np.linalg.norm(axis)).as_matrix()
        T_est = T_gt @ make_T(dR, rng.normal(scale=0.2, size=3))
        assert rmse_3dmatch(T_est, T_gt, info) == pytest.approx(_cast_style_rmse(T_est, T_gt, info), rel=1e-9)


def test_rmse_3dmatch_exact_on_small_motions_of_the_info_points():
    # the info form is the linearised point RMSE: for a tiny motion it matches the true RMSE over the points
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(200, 3))
    J = np.zeros((200, 3, 6))
    J[:, :, :3] = np.eye(3)
    for k, p in enumerate(pts):
        J[k, :, 3:] = -2.0 * np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
    info = np.einsum("kij,kil->jl", J, J)  # info[0, 0] == 200
    from scipy.spatial.transform import Rotation

    dT = make_T(Rotation.from_rotvec([1e-4, -2e-4, 3e-4]).as_matrix(), [1e-4, 2e-4, -1e-4])
    assert rmse_3dmatch(dT, np.eye(4), info) == pytest.approx(rmse(pts, dT, np.eye(4)), rel=1e-3)


def test_rmse_3dmatch_batched_and_torch():
    torch = pytest.importorskip("torch")
    T = np.stack([make_T(rot_z(60), (0.1, 0, 0)), make_T(t=(0.3, 0, 0.4))])
    infos = np.stack([INFO, np.diag([5.0] * 6)])
    out = rmse_3dmatch(torch.tensor(T), torch.eye(4, dtype=torch.float64), torch.tensor(infos))
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(out, [np.sqrt(1.06), 0.5])


def test_rmse_3dmatch_bad_info():
    with pytest.raises(ValueError, match=r"info must be the 6x6 information matrix"):
        rmse_3dmatch(np.eye(4), np.eye(4), np.eye(5))
    with pytest.raises(ValueError, match=r"info\[0, 0\] .* must be > 0"):
        rmse_3dmatch(np.eye(4), np.eye(4), np.zeros((6, 6)))
    asym = INFO.copy()
    asym[0, 5] = 0.0
    with pytest.raises(ValueError, match=r"info must be symmetric"):
        rmse_3dmatch(np.eye(4), np.eye(4), asym)
    nan = INFO.copy()
    nan[2, 2] = np.nan
    with pytest.raises(ValueError, match=r"info contains 1 NaN"):
        rmse_3dmatch(np.eye(4), np.eye(4), nan)


# ---------------------------------------------------------------- properties

from hypothesis import given, strategies as st  # noqa: E402


@st.composite
def _rigid(draw):
    from scipy.spatial.transform import Rotation

    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-5, 5, size=3))


@given(_rigid(), _rigid(), _rigid())
def test_errors_are_invariant_to_a_common_change_of_frame(A, T_est, T_gt):
    # RRE is invariant to left-multiplying both rotations; the 3DMatch RMSE depends on T_gt^-1 T_est only
    assert rotation_error(A @ T_est, A @ T_gt) == pytest.approx(rotation_error(T_est, T_gt), abs=1e-4)
    assert rotation_error(T_est, T_gt) == pytest.approx(rotation_error(T_gt, T_est), abs=1e-6)
    info = np.diag([10.0, 10.0, 10.0, 3.0, 2.0, 1.0])
    assert rmse_3dmatch(A @ T_est, A @ T_gt, info) == pytest.approx(rmse_3dmatch(T_est, T_gt, info), rel=1e-6, abs=1e-9)
    # RTE is the distance between translations, so a common translation cancels
    shift = make_T(t=A[:3, 3])
    assert translation_error(shift @ T_est, shift @ T_gt) == pytest.approx(translation_error(T_est, T_gt), abs=1e-9)
