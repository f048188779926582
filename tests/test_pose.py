"""fdn.geometry.pose against scipy rotations and closed forms (float32 and float64)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fdn.geometry.pose import (
    euler_to_matrix,
    invert_transform,
    make_transform,
    matrix_to_euler,
    matrix_to_quaternion,
    pose_to_transform,
    quaternion_to_matrix,
    scale_translation,
    vehicle_displacement,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-6, torch.float64: 1e-12}


def npy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64)


def random_angles(rng: np.random.Generator, n: int) -> np.ndarray:
    # ry inside (-pi/2, pi/2) so that the Euler decomposition is unique
    return np.stack([rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-math.pi, math.pi, n)], -1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_euler_to_matrix_matches_scipy_extrinsic_xyz(dtype):
    angles = random_angles(np.random.default_rng(0), 500)
    R = euler_to_matrix(torch.as_tensor(angles, dtype=dtype))
    assert R.shape == (500, 3, 3) and R.dtype == dtype
    ref = Rotation.from_euler("xyz", angles).as_matrix()  # lower-case: extrinsic, R = Rz Ry Rx
    np.testing.assert_allclose(npy(R), ref, atol=TOL[dtype])
    # explicit composition: rotate about x first, then y, then z
    rx, ry, rz = angles[7]
    Rx = np.array([[1, 0, 0], [0, math.cos(rx), -math.sin(rx)], [0, math.sin(rx), math.cos(rx)]])
    Ry = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    Rz = np.array([[math.cos(rz), -math.sin(rz), 0], [math.sin(rz), math.cos(rz), 0], [0, 0, 1]])
    np.testing.assert_allclose(npy(R[7]), Rz @ Ry @ Rx, atol=TOL[dtype])


def test_euler_batched_shape_and_small_angles():
    angles = torch.zeros(2, 4, 3, dtype=torch.float64)
    R = euler_to_matrix(angles)
    assert R.shape == (2, 4, 3, 3)
    np.testing.assert_allclose(npy(R), np.broadcast_to(np.eye(3), (2, 4, 3, 3)), atol=0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_to_euler_round_trip(dtype):
    angles = random_angles(np.random.default_rng(1), 500)
    ref = Rotation.from_euler("xyz", angles).as_matrix()
    back = matrix_to_euler(torch.as_tensor(ref, dtype=dtype))
    assert back.shape == (500, 3) and back.dtype == dtype
    tol = 1e-9 if dtype == torch.float64 else 5e-4
    np.testing.assert_allclose(npy(back), angles, atol=tol)
    np.testing.assert_allclose(npy(back), Rotation.from_matrix(ref).as_euler("xyz"), atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_scalar_last_matches_scipy(dtype):
    q = Rotation.random(300, random_state=3).as_quat()  # (x, y, z, w)
    R = quaternion_to_matrix(torch.as_tensor(q, dtype=dtype))
    assert R.shape == (300, 3, 3) and R.dtype == dtype
    np.testing.assert_allclose(npy(R), Rotation.from_quat(q).as_matrix(), atol=TOL[dtype] * 5)
    back = matrix_to_quaternion(torch.as_tensor(Rotation.from_quat(q).as_matrix(), dtype=dtype))
    assert back.shape == (300, 4)
    b = npy(back)
    sign = np.sign(np.sum(b * q, axis=-1, keepdims=True))  # q and -q are the same rotation
    np.testing.assert_allclose(b * sign, q, atol=1e-9 if dtype == torch.float64 else 1e-5)
    # the rotation by 90 deg about z: (0, 0, sin 45, cos 45) in scalar-last order
    Rz = quaternion_to_matrix(torch.tensor([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], dtype=torch.float64))
    np.testing.assert_allclose(npy(Rz), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # near-180-degree rotations (w ~ 0), where naive conversions lose precision
    qs = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0.6, 0.8, 0, 1e-9]])
    qs /= np.linalg.norm(qs, axis=-1, keepdims=True)
    bq = npy(matrix_to_quaternion(torch.as_tensor(Rotation.from_quat(qs).as_matrix(), dtype=torch.float64)))
    sign = np.sign(np.sum(bq * qs, axis=-1, keepdims=True))
    np.testing.assert_allclose(bq * sign, qs, atol=1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_make_invert_and_compose_transforms(dtype):
    rng = np.random.default_rng(4)
    angles = random_angles(rng, 50)
    t = rng.uniform(-5, 5, (50, 3))
    R = euler_to_matrix(torch.as_tensor(angles, dtype=dtype))
    T = make_transform(R, torch.as_tensor(t, dtype=dtype))
    assert T.shape == (50, 4, 4) and T.dtype == dtype
    Tn = npy(T)
    np.testing.assert_allclose(Tn[:, :3, :3], Rotation.from_euler("xyz", angles).as_matrix(), atol=TOL[dtype])
    np.testing.assert_allclose(Tn[:, :3, 3], t, atol=TOL[dtype] * 10)
    np.testing.assert_allclose(Tn[:, 3], np.broadcast_to([0, 0, 0, 1], (50, 4)), atol=0)
    Ti = invert_transform(T)
    eye = np.broadcast_to(np.eye(4), (50, 4, 4))
    np.testing.assert_allclose(npy(Ti @ T), eye, atol=TOL[dtype] * 20)
    np.testing.assert_allclose(npy(T @ Ti), eye, atol=TOL[dtype] * 20)
    np.testing.assert_allclose(npy(Ti), np.linalg.inv(Tn), atol=TOL[dtype] * 20)
    # X_a = T_a_b X_b; composing T_a_c = T_a_b T_b_c maps c -> a, and inv(T_a_c) = inv(T_b_c) inv(T_a_b)
    T_ab, T_bc = T[:25], T[25:]
    X_c = rng.uniform(-3, 3, (25, 4))
    X_c[:, 3] = 1
    X_a_composed = npy((T_ab @ T_bc) @ torch.as_tensor(X_c, dtype=dtype)[..., None])[..., 0]
    R_ab, t_ab = Rotation.from_euler("xyz", angles[:25]), t[:25]
    R_bc, t_bc = Rotation.from_euler("xyz", angles[25:]), t[25:]
    X_a_ref = R_ab.apply(R_bc.apply(X_c[:, :3]) + t_bc) + t_ab
    np.testing.assert_allclose(X_a_composed[:, :3], X_a_ref, atol=TOL[dtype] * 100)
    np.testing.assert_allclose(
        npy(invert_transform(T_ab @ T_bc)), npy(invert_transform(T_bc) @ invert_transform(T_ab)), atol=TOL[dtype] * 100
    )


def test_pose_to_transform_is_euler_then_translation():
    rng = np.random.default_rng(5)
    angles = torch.as_tensor(random_angles(rng, 8))
    t = torch.as_tensor(rng.uniform(-1, 1, (8, 3)))
    T = pose_to_transform(angles, t)
    np.testing.assert_allclose(npy(T), npy(make_transform(euler_to_matrix(angles), t)), atol=1e-15)
    assert T.shape == (8, 4, 4)


def test_pose_gradients_flow():
    angles = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[0.5, 0.1, -0.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(pose_to_transform, (angles, t))
    assert torch.autograd.gradcheck(euler_to_matrix, (angles,))


def test_vehicle_displacement_closed_form():
    # 36 km/h and 54 km/h (10 and 15 m/s) over 100 ms: 0.5 * 25 * 0.1 = 1.25 m
    d = vehicle_displacement(36.0, 54.0, 1_000_000, 1_100_000)
    assert float(d) == pytest.approx(1.25, rel=1e-12)
    # order of the frames does not matter (|t_b - t_a|)
    assert float(vehicle_displacement(54.0, 36.0, 1_100_000, 1_000_000)) == pytest.approx(1.25, rel=1e-12)
    rng = np.random.default_rng(6)
    va, vb = rng.uniform(0, 130, 64), rng.uniform(0, 130, 64)
    ta = rng.integers(0, 10**12, 64)
    tb = ta + rng.integers(-200_000, 200_000, 64)
    d = vehicle_displacement(torch.as_tensor(va), torch.as_tensor(vb), torch.as_tensor(ta), torch.as_tensor(tb))
    ref = 0.5 * (va / 3.6 + vb / 3.6) * np.abs(tb - ta) * 1e-6
    assert d.shape == (64,)
    np.testing.assert_allclose(npy(d), ref, rtol=1e-9)
    # realistic microsecond timestamps (~1.5e15) keep their precision
    t0 = 1_545_000_000_123_456
    assert float(vehicle_displacement(36.0, 36.0, t0, t0 + 33_333)) == pytest.approx(10 * 0.033333, rel=1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_scale_translation_norm_and_direction(dtype):
    rng = np.random.default_rng(7)
    t = rng.normal(size=(6, 5, 3))
    dx = rng.uniform(0.1, 3.0, (6, 5))
    out = scale_translation(torch.as_tensor(t, dtype=dtype), torch.as_tensor(dx, dtype=dtype))
    assert out.shape == (6, 5, 3) and out.dtype == dtype
    o = npy(out)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(np.linalg.norm(o, axis=-1), dx, rtol=tol)
    np.testing.assert_allclose(o / dx[..., None], t / np.linalg.norm(t, axis=-1, keepdims=True), atol=tol)
    # a translation shorter than eps is not blown up: t / eps * dx
    small = torch.tensor([[1e-8, 0.0, 0.0]], dtype=dtype)
    s = scale_translation(small, torch.tensor([2.0], dtype=dtype), eps=1e-6)
    np.testing.assert_allclose(npy(s), [[2e-2, 0.0, 0.0]], rtol=1e-5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_scale_translation_zero_inputs_have_finite_gradients(dtype):
    t = torch.zeros(2, 3, dtype=dtype, requires_grad=True)
    dx = torch.tensor([1.5, 0.0], dtype=dtype, requires_grad=True)
    out = scale_translation(t, dx)
    assert bool(torch.isfinite(out).all())
    np.testing.assert_array_equal(npy(out), 0.0)
    out.sum().backward()
    assert bool(torch.isfinite(t.grad).all()) and bool(torch.isfinite(dx.grad).all())
    # zero speed (static frame), non-zero translation
    t2 = torch.tensor([[0.3, -0.1, 0.9]], dtype=dtype, requires_grad=True)
    dx2 = torch.zeros(1, dtype=dtype, requires_grad=True)
    out2 = scale_translation(t2, dx2)
    np.testing.assert_array_equal(npy(out2), 0.0)
    (out2 * torch.tensor([1.0, 2.0, 3.0], dtype=dtype)).sum().backward()
    assert bool(torch.isfinite(t2.grad).all()) and bool(torch.isfinite(dx2.grad).all())
    # d out / d dx is the unit direction
    np.testing.assert_allclose(float(dx2.grad), float(np.dot([1, 2, 3], [0.3, -0.1, 0.9]) / np.linalg.norm([0.3, -0.1, 0.9])),
                               rtol=1e-5)


def test_scale_translation_gradcheck():
    t = torch.tensor([[0.3, -0.1, 0.9], [1e-3, 2e-3, -1e-3]], dtype=torch.float64, requires_grad=True)
    dx = torch.tensor([1.2, 0.4], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(scale_translation, (t, dx), eps=1e-7, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.55, 1.55), st.floats(-3.1, 3.1))
def test_property_euler_round_trip(rx, ry, rz):
    angles = np.array([rx, ry, rz])
    R = euler_to_matrix(torch.as_tensor(angles))
    np.testing.assert_allclose(npy(R), Rotation.from_euler("xyz", angles).as_matrix(), atol=1e-12)
    back = npy(matrix_to_euler(R))
    # same rotation (angles agree unless close to the gimbal lock at |ry| = pi/2)
    np.testing.assert_allclose(Rotation.from_euler("xyz", back).as_matrix(), npy(R), atol=1e-9)
    if abs(ry) < 1.5:
        np.testing.assert_allclose(back, angles, atol=1e-8)
