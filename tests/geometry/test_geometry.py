"""pcreg.geometry: SE(3) algebra, random rotations, conversions; numpy/torch parity, gradients, bad inputs."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcreg import geometry as G

torch = pytest.importorskip("torch")

SEEDS = st.integers(0, 2**32 - 1)


def rot(axis, deg):
    """Reference rotation about a coordinate axis (independent of the module)."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def is_rotation(R, atol=1e-10):
    R = np.asarray(R)
    eye = np.broadcast_to(np.eye(3), R.shape)
    return np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol) and np.allclose(np.linalg.det(R), 1.0, atol=atol)


# ------------------------------------------------------------------------------------------ transforms


def test_apply_transform_matches_definition():
    rng = np.random.default_rng(0)
    T = G.random_transform(rng=1)
    pts = rng.normal(size=(7, 3))
    expected = np.array([T[:3, :3] @ p + T[:3, 3] for p in pts])
    np.testing.assert_allclose(G.apply_transform(pts, T), expected, atol=1e-12)


def test_apply_transform_batching_and_broadcasting():
    rng = np.random.default_rng(0)
    Ts = G.random_transform(rng=1, size=4)
    pts = rng.normal(size=(4, 6, 3))
    out = G.apply_transform(pts, Ts)
    for b in range(4):
        np.testing.assert_allclose(out[b], G.apply_transform(pts[b], Ts[b]), atol=1e-12)
    # one transform for a batch of clouds, a batch of transforms for one cloud
    np.testing.assert_allclose(G.apply_transform(pts, Ts[0])[2], G.apply_transform(pts[2], Ts[0]), atol=1e-12)
    out = G.apply_transform(pts[0], Ts)
    assert out.shape == (4, 6, 3)
    np.testing.assert_allclose(out[3], G.apply_transform(pts[0], Ts[3]), atol=1e-12)
    with pytest.raises(ValueError, match="batch sizes must match"):
        G.apply_transform(pts, Ts[:3])


def test_apply_transform_keeps_float_dtype_and_promotes_ints():
    T = G.random_transform(rng=0)
    assert G.apply_transform(np.zeros((3, 3), np.float32), T).dtype == np.float32
    assert G.apply_transform(np.zeros((3, 3), np.int64), T).dtype == np.float64
    out = G.apply_transform(torch.zeros(3, 3, dtype=torch.float32), T)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    # numpy points with a tensor transform stay numpy
    out = G.apply_transform(np.zeros((3, 3), np.float32), torch.as_tensor(T))
    assert isinstance(out, np.ndarray) and out.dtype == np.float32


@settings(max_examples=25, deadline=None)
@given(SEEDS, st.booleans())
def test_invert_compose_roundtrip(seed, batched):
    T = G.random_transform(rng=seed, size=3 if batched else None)
    I = G.compose(T, G.invert_transform(T))
    np.testing.assert_allclose(I, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(G.invert_transform(T), np.linalg.inv(T), atol=1e-10)


def test_compose_order_is_matrix_product_and_chains_frames():
    rng = np.random.default_rng(3)
    T_b_a, T_c_b, T_d_c = G.random_transform(rng=rng, size=3)
    np.testing.assert_allclose(G.compose(T_c_b, T_b_a), T_c_b @ T_b_a)
    np.testing.assert_allclose(G.compose(T_d_c, T_c_b, T_b_a), T_d_c @ T_c_b @ T_b_a)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(
        G.apply_transform(p, G.compose(T_c_b, T_b_a)), G.apply_transform(G.apply_transform(p, T_b_a), T_c_b), atol=1e-12
    )
    # a single transform is copied, broadcasting against a batch
    T = G.random_transform(rng=0)
    out = G.compose(T)
    assert out is not T and np.array_equal(out, T)
    batch = G.random_transform(rng=1, size=2)
    np.testing.assert_allclose(G.compose(T, batch)[1], T @ batch[1])
    with pytest.raises(TypeError, match="at least one"):
        G.compose()
    with pytest.raises(ValueError, match="batch sizes must match"):
        G.compose(batch, G.random_transform(rng=2, size=3))
    with pytest.raises(ValueError, match=r"transforms\[1\] must have shape"):
        G.compose(T, np.eye(3))


def test_make_and_split_roundtrip_and_broadcast():
    R = G.random_rotation(rng=0)
    t = np.array([1.0, -2.0, 3.0])
    T = G.make_transform(R, t)
    R2, t2 = G.split_transform(T)
    np.testing.assert_array_equal(R2, R)
    np.testing.assert_array_equal(t2, t)
    R2[0, 0] = 99.0  # a copy, not a view
    assert T[0, 0] != 99.0
    np.testing.assert_array_equal(G.make_transform(R)[:3, 3], np.zeros(3))
    Rs = G.random_rotation(rng=1, size=3)
    assert G.make_transform(Rs, t).shape == (3, 4, 4)
    assert G.make_transform(R, np.ones((5, 3))).shape == (5, 4, 4)
    with pytest.raises(ValueError, match="batch sizes must match"):
        G.make_transform(Rs, np.ones((2, 3)))


def test_make_transform_rejects_non_rotations():
    with pytest.raises(ValueError, match="R must be a rotation matrix.*project_to_rotation"):
        G.make_transform(2 * np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="reflection"):
        G.make_transform(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"t must have shape \(3,\)"):
        G.make_transform(np.eye(3), np.zeros(4))


def test_invert_rejects_non_rigid_and_bad_shapes():
    S = np.eye(4)
    S[0, 0] = 2.0
    with pytest.raises(ValueError, match="T must be a rigid transform"):
        G.invert_transform(S)
    with pytest.raises(ValueError, match=r"T must have shape.*pad a 3x4"):
        G.invert_transform(np.eye(4)[:3])


# ------------------------------------------------------------------------------ random rotations


@settings(max_examples=30, deadline=None)
@given(SEEDS, st.floats(0.0, 180.0), st.booleans())
def test_random_rotation_angle_bound(seed, max_angle, degrees):
    bound = max_angle if degrees else np.radians(max_angle)
    R = G.random_rotation(rng=seed, max_angle=bound, degrees=degrees, size=16)
    assert is_rotation(R)
    angles = G.rotation_angle(R, degrees=degrees)
    assert np.all(angles <= bound * (1 + 1e-9) + 1e-7)


def test_random_rotation_is_seeded_local_and_sized():
    a = G.random_rotation(rng=5)
    np.random.seed(0)
    b = G.random_rotation(rng=5)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (3, 3) and G.random_rotation(rng=5, size=4).shape == (4, 3, 3)
    gen = np.random.default_rng(1)
    assert not np.array_equal(G.random_rotation(gen), G.random_rotation(gen))
    with pytest.raises(ValueError, match="max_angle must be <= 180"):
        G.random_rotation(max_angle=200)
    with pytest.raises(ValueError, match="max_angle must be <= 3.14"):
        G.random_rotation(max_angle=4.0, degrees=False)
    with pytest.raises(TypeError, match="rng must be None"):
        G.random_rotation(rng="seed")
    with pytest.raises(ValueError, match="size must be >= 1"):
        G.random_rotation(size=0)
    # a unit flag that is not a bool must not silently pick one unit
    with pytest.raises(TypeError, match="degrees must be True or False"):
        G.random_rotation(max_angle=30.0, degrees="radians")
    with pytest.raises(TypeError, match="degrees must be True or False"):
        G.random_transform(max_angle=30.0, degrees=0)
    with pytest.raises(TypeError, match="degrees must be True or False"):
        G.rotation_angle(np.eye(3), degrees="no")


def test_random_rotation_is_haar_uniform():
    R = G.random_rotation(rng=0, size=20000)
    # E[R] = 0 under the Haar measure, and P(angle <= theta) = (theta - sin theta) / pi
    assert np.abs(R.mean(axis=0)).max() < 0.02
    angles = G.rotation_angle(R, degrees=False)
    for theta in (np.pi / 4, np.pi / 2, 3 * np.pi / 4):
        assert abs((angles <= theta).mean() - (theta - np.sin(theta)) / np.pi) < 0.012


def test_bounded_random_rotation_has_uniform_angle_and_axis():
    R = G.random_rotation(rng=0, max_angle=60.0, size=20000)
    angles = G.rotation_angle(R)
    assert abs(angles.mean() - 30.0) < 0.5
    axes = G.rotation_to_axis_angle(R) / np.radians(angles)[:, None]
    assert np.abs(axes.mean(axis=0)).max() < 0.03


def test_random_transform_translation_bound():
    T = G.random_transform(rng=0, max_angle=10.0, max_translation=0.25, size=500)
    norms = np.linalg.norm(T[:, :3, 3], axis=1)
    assert norms.max() <= 0.25 and norms.max() > 0.2
    assert is_rotation(T[:, :3, :3]) and np.all(T[:, 3] == [0, 0, 0, 1])
    assert np.all(G.rotation_angle(T) <= 10.0 + 1e-9)
    np.testing.assert_array_equal(G.random_transform(rng=3), G.random_transform(rng=3))
    with pytest.raises(ValueError, match="max_translation must be >= 0"):
        G.random_transform(max_translation=-1.0)


# -------------------------------------------------------------------------------------- quaternions


@settings(max_examples=50, deadline=None)
@given(SEEDS)
def test_quaternion_roundtrip_and_canonical_sign(seed):
    q = np.random.default_rng(seed).normal(size=(8, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = G.quaternion_to_rotation(q)
    assert is_rotation(R)
    np.testing.assert_allclose(G.quaternion_to_rotation(-q), R, atol=1e-14)
    q2 = G.rotation_to_quaternion(R)
    assert np.all(q2[:, 0] >= 0)
    canonical = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(q2, canonical, atol=1e-12)
    np.testing.assert_allclose(G.quaternion_to_rotation(q2), R, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("deg", [0.0, 1e-7, 90.0, 179.0, 179.9999, 180.0])
def test_quaternion_accurate_on_every_shepperd_branch(axis, deg):
    R = rot(axis, deg)
    q = G.rotation_to_quaternion(R)
    half = np.radians(deg) / 2
    expected = np.zeros(4)
    expected[0] = np.cos(half)
    expected[1 + axis] = np.sin(half)
    np.testing.assert_allclose(q, expected, atol=1e-13)
    np.testing.assert_allclose(G.quaternion_to_rotation(q), R, atol=1e-13)


def test_quaternion_sign_for_half_turns_is_canonical():
    # w == 0: the first non-zero of (x, y, z) is positive
    q = G.rotation_to_quaternion(G.quaternion_to_rotation([0.0, 0.0, -0.6, 0.8]))
    np.testing.assert_allclose(q, [0.0, 0.0, 0.6, -0.8], atol=1e-14)
    q = G.rotation_to_quaternion(rot(2, 180.0))
    np.testing.assert_allclose(q, [0.0, 0.0, 0.0, 1.0], atol=1e-14)


def test_quaternion_known_value_and_normalisation():
    R = G.quaternion_to_rotation([2.0, 0.0, 0.0, 2.0])  # 90 degrees about z, not unit
    np.testing.assert_allclose(R, rot(2, 90.0), atol=1e-14)
    with pytest.raises(ValueError, match="zero norm"):
        G.quaternion_to_rotation(np.zeros(4))
    with pytest.raises(ValueError, match=r"q must have shape \(4,\)"):
        G.quaternion_to_rotation(np.zeros(3))
    with pytest.raises(ValueError, match=r"R must be a rotation matrix"):
        G.rotation_to_quaternion(np.ones((3, 3)))


# ------------------------------------------------------------------------ angles, projection, axis-angle


def test_rotation_angle_values_shapes_and_clipping():
    assert G.rotation_angle(rot(0, 30.0)) == pytest.approx(30.0, abs=1e-10)
    assert isinstance(G.rotation_angle(np.eye(3)), float)
    T = G.make_transform(rot(1, 45.0), [1.0, 2.0, 3.0])
    assert G.rotation_angle(T) == pytest.approx(45.0, abs=1e-10)
    assert G.rotation_angle(T, degrees=False) == pytest.approx(np.pi / 4, abs=1e-12)
    np.testing.assert_allclose(G.rotation_angle(np.stack([rot(2, 10.0), rot(2, 170.0)])), [10.0, 170.0], atol=1e-9)
    # slightly non-orthonormal input: clipped, never NaN
    assert G.rotation_angle(np.eye(3) * (1 + 1e-9)) == 0.0
    assert G.rotation_angle(-np.eye(3) * (1 + 1e-9) + 2 * np.diag([0, 0, 1.0])) == pytest.approx(180.0)
    with pytest.raises(ValueError, match=r"R must have shape"):
        G.rotation_angle(np.eye(2))


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_project_to_rotation(seed):
    rng = np.random.default_rng(seed)
    R = G.random_rotation(rng=rng)
    np.testing.assert_allclose(G.project_to_rotation(R), R, atol=1e-12)
    noisy = R + 1e-3 * rng.normal(size=(3, 3))
    P = G.project_to_rotation(noisy)
    assert is_rotation(P)
    # nearest: no other rotation nearby is closer in Frobenius norm
    for _ in range(20):
        other = G.random_rotation(rng=rng, max_angle=0.5) @ P
        assert np.linalg.norm(noisy - P) <= np.linalg.norm(noisy - other) + 1e-12
    M = rng.normal(size=(4, 3, 3))
    assert is_rotation(G.project_to_rotation(M))  # det fix: reflections come back proper


def test_project_to_rotation_repairs_what_validation_rejects():
    M = G.random_rotation(rng=0) * 1.01
    with pytest.raises(ValueError, match="project_to_rotation"):
        G.make_transform(M)
    assert is_rotation(G.make_transform(G.project_to_rotation(M))[:3, :3])


@settings(max_examples=40, deadline=None)
@given(SEEDS, st.floats(0.0, np.pi - 1e-6))
def test_axis_angle_roundtrip(seed, angle):
    axis = np.random.default_rng(seed).normal(size=3)
    axis /= np.linalg.norm(axis)
    v = axis * angle
    R = G.axis_angle_to_rotation(v)
    assert is_rotation(R)
    assert G.rotation_angle(R, degrees=False) == pytest.approx(angle, abs=1e-7)
    np.testing.assert_allclose(G.rotation_to_axis_angle(R), v, atol=1e-9)


def test_axis_angle_small_and_zero():
    np.testing.assert_array_equal(G.axis_angle_to_rotation(np.zeros(3)), np.eye(3))
    v = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(G.rotation_to_axis_angle(G.axis_angle_to_rotation(v)), v, rtol=1e-6, atol=1e-20)
    np.testing.assert_allclose(G.axis_angle_to_rotation([0.0, 0.0, np.pi / 2]), rot(2, 90.0), atol=1e-15)


# ------------------------------------------------------------------------------------ torch parity


def test_torch_matches_numpy_and_keeps_kind():
    rng = np.random.default_rng(0)
    T = G.random_transform(rng=1, size=2)
    pts = rng.normal(size=(2, 5, 3))
    R = T[:, :3, :3]
    cases = [
        (G.apply_transform, (pts, T)),
        (G.invert_transform, (T,)),
        (G.compose, (T, T[0])),
        (G.make_transform, (R, T[:, :3, 3])),
        (G.rotation_to_quaternion, (R,)),
        (G.quaternion_to_rotation, (rng.normal(size=(2, 4)),)),
        (G.rotation_angle, (R,)),
        (G.project_to_rotation, (rng.normal(size=(2, 3, 3)),)),
        (G.axis_angle_to_rotation, (rng.normal(size=(2, 3)),)),
        (G.rotation_to_axis_angle, (R,)),
    ]
    for fn, args in cases:
        ref = fn(*args)
        for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-4)):
            out = fn(*[torch.as_tensor(a, dtype=dtype) for a in args])
            assert isinstance(out, torch.Tensor) and out.dtype == dtype, fn.__name__
            np.testing.assert_allclose(out.numpy(), ref, atol=tol, err_msg=fn.__name__)
    R_t, t_t = G.split_transform(torch.as_tensor(T))
    np.testing.assert_array_equal(R_t.numpy(), R)
    np.testing.assert_array_equal(t_t.numpy(), T[:, :3, 3])


def test_torch_gradients():
    from torch.autograd import gradcheck

    rng = np.random.default_rng(0)
    f64 = dict(dtype=torch.float64)
    pts = torch.tensor(rng.normal(size=(4, 3)), requires_grad=True, **f64)
    T = torch.tensor(G.random_transform(rng=1), requires_grad=True, **f64)
    assert gradcheck(G.apply_transform, (pts, T))
    q = torch.tensor(rng.normal(size=(2, 4)), requires_grad=True, **f64)
    assert gradcheck(G.quaternion_to_rotation, (q,))
    v = torch.tensor(rng.normal(size=(2, 3)), requires_grad=True, **f64)
    assert gradcheck(G.axis_angle_to_rotation, (v,))
    M = torch.tensor(rng.normal(size=(3, 3)), requires_grad=True, **f64)
    assert gradcheck(G.project_to_rotation, (M,))
    # the rotation-vector map is differentiable at zero, with the identity Jacobian of the skew map
    z = torch.zeros(3, requires_grad=True, **f64)
    G.axis_angle_to_rotation(z)[1, 0].backward()
    np.testing.assert_allclose(z.grad.numpy(), [0.0, 0.0, 1.0], atol=1e-12)
    # quaternion of a rotation: finite gradients on every branch
    for axis in range(3):
        R = torch.tensor(rot(axis, 170.0), requires_grad=True, **f64)
        G.rotation_to_quaternion(R).sum().backward()
        assert torch.isfinite(R.grad).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_tensors_on_different_devices_rejected():
    with pytest.raises(ValueError, match="one device"):
        G.apply_transform(torch.zeros(3, 3, device="cuda"), torch.eye(4))


# -------------------------------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    "points, exc, match",
    [
        (np.full((4, 3), np.nan), ValueError, "points contains 12 NaN"),
        (np.array([[0.0, 0.0, np.inf]] * 2), ValueError, "points contains 2 NaN or infinite"),
        (np.zeros((3, 5)), ValueError, "looks transposed"),
        (np.zeros((0, 3)), ValueError, "points has no points"),
        (np.zeros((4, 2)), ValueError, r"points must have shape \(N, 3\)"),
        (np.array([["a", "b", "c"]]), TypeError, "points must hold numbers"),
        (None, TypeError, "points must be a numpy array"),
    ],
)
def test_apply_transform_bad_points(points, exc, match):
    with pytest.raises(exc, match=match):
        G.apply_transform(points, np.eye(4))


def test_bad_transforms_name_the_argument():
    T = np.eye(4)
    T[0, 0] = np.nan
    with pytest.raises(ValueError, match="T contains 1 NaN"):
        G.apply_transform(np.zeros((2, 3)), T)
    with pytest.raises(ValueError, match=r"T must have shape \(4, 4\)"):
        G.split_transform(np.eye(3))
    with pytest.raises(TypeError, match="M must be real-valued"):
        G.project_to_rotation(np.eye(3, dtype=complex))


def test_import_loads_neither_torch_nor_open3d():
    code = "import sys, pcreg.geometry, pcreg.solvers; print('torch' in sys.modules, 'open3d' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
