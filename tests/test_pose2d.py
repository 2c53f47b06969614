"""2D poses: wrap_angle, compose / invert / apply / apply_inverse, add_delta, quaternions, pose_error."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from psmnet_core.geometry import pose2d as P


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-math.pi, math.pi, n)], -1)


def _angle_close(a, b, atol=1e-9):
    d = np.asarray(a) - np.asarray(b)
    return np.abs(np.arctan2(np.sin(d), np.cos(d))).max() < atol


def test_wrap_angle_edges():
    assert P.wrap_angle(math.pi) == math.pi
    assert P.wrap_angle(-math.pi) == math.pi
    assert P.wrap_angle(0.0) == 0.0
    assert P.wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert P.wrap_angle(-3 * math.pi) == pytest.approx(math.pi)
    assert P.wrap_angle(2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert P.wrap_angle(-0.5) == -0.5
    a = np.array([math.pi, -math.pi, 0.0, 7.0, -7.0])
    w = P.wrap_angle(a)
    assert w[0] == math.pi and w[1] == math.pi
    t = P.wrap_angle(torch.tensor(a, dtype=torch.float64))
    assert t[0].item() == math.pi and t[1].item() == math.pi
    np.testing.assert_allclose(t.numpy(), w)
    # float32: float32(pi) stays, float32(-pi) becomes float32(pi)
    t32 = P.wrap_angle(torch.tensor([math.pi, -math.pi], dtype=torch.float32))
    assert t32.dtype == torch.float32
    assert (t32 == torch.tensor(math.pi, dtype=torch.float32)).all()


@pytest.mark.parametrize("lib", ["numpy", "torch"])
def test_wrap_angle_range_and_equivalence(lib):
    rng = np.random.default_rng(1)
    a = np.concatenate([rng.uniform(-100, 100, 20000), np.arange(-20, 21) * math.pi])
    w = P.wrap_angle(a) if lib == "numpy" else P.wrap_angle(torch.tensor(a)).numpy()
    assert (w > -math.pi).all() and (w <= math.pi).all()
    assert _angle_close(w, a, 1e-9)
    # already-wrapped values are untouched
    inside = rng.uniform(-math.pi + 1e-9, math.pi, 1000)
    wi = P.wrap_angle(inside) if lib == "numpy" else P.wrap_angle(torch.tensor(inside)).numpy()
    np.testing.assert_allclose(wi, inside, atol=1e-12)


def test_rot2_and_apply_match_conventions():
    r = P.rot2(np.array(math.pi / 2))
    np.testing.assert_allclose(r, [[0, -1], [1, 0]], atol=1e-12)
    # p_A = R(yaw) p_B + t
    pose = np.array([1.0, 2.0, math.pi / 2])
    np.testing.assert_allclose(P.apply(pose, np.array([[1.0, 0.0]])), [[1.0, 3.0]], atol=1e-12)
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(7, 2))
    pose = _random_poses(rng, 1)[0]
    expected = pts @ P.rot2(pose[2]).T + pose[:2]
    np.testing.assert_allclose(P.apply(pose, pts), expected, atol=1e-12)


@pytest.mark.parametrize("lib", ["numpy", "torch"])
def test_apply_inverse_compose_invert_consistency(lib):
    rng = np.random.default_rng(3)
    n = 50
    ab, bc = _random_poses(rng, n), _random_poses(rng, n)
    pts = rng.normal(scale=3, size=(n, 11, 2))
    if lib == "torch":
        ab, bc, pts = (torch.tensor(x) for x in (ab, bc, pts))
    npy = (lambda x: x.numpy()) if lib == "torch" else (lambda x: x)

    # apply_inverse undoes apply, batched (n poses, n x 11 points)
    p_a = P.apply(ab, pts)
    assert tuple(p_a.shape) == (n, 11, 2)
    np.testing.assert_allclose(npy(P.apply_inverse(ab, p_a)), npy(pts), atol=1e-10)
    # applying the inverse pose equals apply_inverse
    inv = P.invert(ab)
    np.testing.assert_allclose(npy(P.apply(inv, pts)), npy(P.apply_inverse(ab, pts)), atol=1e-10)
    # invert twice is the identity (yaw modulo 2 pi)
    inv2 = npy(P.invert(inv))
    np.testing.assert_allclose(inv2[:, :2], npy(ab)[:, :2], atol=1e-10)
    assert _angle_close(inv2[:, 2], npy(ab)[:, 2])
    # compose(a_b, b_c) applied to points of C equals applying b_c then a_b
    ac = P.compose(ab, bc)
    np.testing.assert_allclose(npy(P.apply(ac, pts)), npy(P.apply(ab, P.apply(bc, pts))), atol=1e-10)
    assert (npy(ac)[:, 2] > -math.pi).all() and (npy(ac)[:, 2] <= math.pi).all()
    # a pose composed with its inverse is the identity
    ident = npy(P.compose(ab, inv))
    np.testing.assert_allclose(ident[:, :2], 0.0, atol=1e-10)
    assert _angle_close(ident[:, 2], 0.0)


def test_apply_one_pose_many_points_and_many_poses_one_point_set():
    rng = np.random.default_rng(4)
    poses = _random_poses(rng, 3)
    pts = rng.normal(size=(5, 2))
    out = P.apply(poses, pts)  # (3, 3) poses against (5, 2) shared points
    assert out.shape == (3, 5, 2)
    for k in range(3):
        np.testing.assert_allclose(out[k], P.apply(poses[k], pts), atol=1e-12)


def test_apply_is_differentiable_in_torch():
    pose = torch.tensor([0.3, -0.2, 0.4], dtype=torch.float64, requires_grad=True)
    pts = torch.tensor([[1.0, 2.0], [-0.5, 0.25]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: P.apply(p, pts), (pose,))
    assert torch.autograd.gradcheck(lambda p: P.apply_inverse(p, pts), (pose,))


def test_add_delta_wraps_yaw():
    guess = np.array([1.0, 2.0, 3.0])
    delta = np.array([0.5, -0.25, 0.5])
    out = P.add_delta(guess, delta)
    np.testing.assert_allclose(out[:2], [1.5, 1.75])
    assert out[2] == pytest.approx(3.5 - 2 * math.pi)
    # exactly -pi comes out as +pi
    assert P.add_delta(np.array([0.0, 0.0, -math.pi / 2]), np.array([0.0, 0.0, -math.pi / 2]))[2] == math.pi
    g = torch.tensor([[0.0, 0.0, 3.0], [1.0, 1.0, -3.0]], requires_grad=True)
    d = torch.tensor([[0.1, 0.2, 0.5], [0.0, 0.0, -0.5]])
    o = P.add_delta(g, d)
    assert o.shape == (2, 3)
    assert (o[:, 2].abs() <= math.pi).all()
    o.sum().backward()
    assert torch.allclose(g.grad, torch.ones_like(g))


def test_pose_error():
    t, r = P.pose_error(np.array([1.0, 1.0, math.pi - 0.1]), np.array([4.0, 5.0, -math.pi + 0.1]))
    assert t == pytest.approx(5.0)
    assert r == pytest.approx(math.degrees(0.2))  # across the +-pi boundary, not 360 - 11.5 degrees
    pred = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, -1.0]])
    true = torch.tensor([[0.0, 2.0, 0.5], [1.0, 0.0, 1.0]])
    t, r = P.pose_error(pred, true)
    np.testing.assert_allclose(t.numpy(), [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(r.numpy(), [math.degrees(0.5), math.degrees(2.0)], rtol=1e-5)


def test_quaternion_round_trip_and_tilt():
    for yaw in np.linspace(-math.pi, math.pi, 37):
        q = P.yaw_to_quaternion(float(yaw))
        assert q[0] == 0.0 and q[1] == 0.0
        assert math.isclose(sum(c * c for c in q), 1.0)
        y, roll, pitch = P.quaternion_to_yaw_roll_pitch(*q)
        assert _angle_close(y, yaw, 1e-12)
        assert abs(roll) < 1e-12 and abs(pitch) < 1e-12
    # not normalised: same rotation
    y, _, _ = P.quaternion_to_yaw_roll_pitch(0.0, 0.0, 2 * math.sin(0.3), 2 * math.cos(0.3))
    assert y == pytest.approx(0.6)
    # a pure roll of 0.2 rad about x and a pure pitch of -0.3 rad about y
    _, roll, pitch = P.quaternion_to_yaw_roll_pitch(math.sin(0.1), 0.0, 0.0, math.cos(0.1))
    assert roll == pytest.approx(0.2) and abs(pitch) < 1e-12
    yaw, roll, pitch = P.quaternion_to_yaw_roll_pitch(0.0, math.sin(-0.15), 0.0, math.cos(-0.15))
    assert pitch == pytest.approx(-0.3) and abs(roll) < 1e-12 and abs(yaw) < 1e-12
    for bad in [(0.0, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 1.0)]:
        with pytest.raises(ValueError, match="no valid rotation"):
            P.quaternion_to_yaw_roll_pitch(*bad)


def test_heading():
    v = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0], [0.0, -3.0]])
    np.testing.assert_allclose(P.heading(v), [0.0, math.pi / 2, math.pi, -math.pi / 2])


def test_mirror_y_reflects_both_frames():
    """A point p_B maps to p_A through the pose; mirrored (y -> -y in both frames), the mirrored point maps
    to the mirrored p_A through the mirrored pose."""
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(-2, 2, 5), rng.uniform(-3, 3, 5)])
    pts = rng.uniform(-3, 3, (5, 7, 2))
    flip = np.array([1.0, -1.0])
    m = P.mirror_y(poses)
    np.testing.assert_allclose(P.apply(m, pts * flip), P.apply(poses, pts) * flip, atol=1e-12)
    np.testing.assert_array_equal(P.mirror_y(m), poses)
    t = P.mirror_y(torch.as_tensor(poses))
    assert isinstance(t, torch.Tensor)
    np.testing.assert_array_equal(t.numpy(), m)
    np.testing.assert_array_equal(P.mirror_y([1.0, 2.0, 0.5]), [1.0, -2.0, -0.5])
