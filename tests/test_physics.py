"""The simulator's numerical core: PCC kinematics, DMSP-10 force map, quasi-static equilibrium."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scp.rig import physics
from scp.rig.physics import (
    DEFAULT_ARM,
    DMSP10_CONTRACTION_PCT,
    DMSP10_FORCE_N,
    DMSP10_FREE_CONTRACTION_PCT,
    DMSP10_PRESSURES_KPA,
    equilibrium_configs,
    equilibrium_poses,
    muscle_lengths,
    pcc_from_lengths,
    segment_transform,
)


def Ry(a: float) -> np.ndarray:
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def Rz(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


# ---------------------------------------------------------------- kinematics
def test_straight_segment_is_a_translation_along_z():
    R, p = segment_transform(np.array([387.5, 0.0, 0.0]))
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(p, [0.0, 0.0, 387.5], atol=1e-12)


@pytest.mark.parametrize("k", [1e-3, 2.5e-3, 5e-3, -3e-3])
@pytest.mark.parametrize("l", [300.0, 400.0])
def test_planar_bend_matches_closed_form(k, l):
    R, p = segment_transform(np.array([l, k, 0.0]))
    expected = [(1 - np.cos(k * l)) / k, 0.0, np.sin(k * l) / k]
    np.testing.assert_allclose(p, expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(R, Ry(k * l), atol=1e-12)


@pytest.mark.parametrize("phi_deg", [0, 37, 120, 200, 300])
def test_general_bend_is_rz_ry_rz(phi_deg):
    phi, kappa, l = np.deg2rad(phi_deg), 2e-3, 400.0
    q = np.array([l, kappa * np.cos(phi), kappa * np.sin(phi)])
    R, p = segment_transform(q)
    np.testing.assert_allclose(R, Rz(phi) @ Ry(kappa * l) @ Rz(-phi), atol=1e-12)
    r = (1 - np.cos(kappa * l)) / kappa
    np.testing.assert_allclose(p, [r * np.cos(phi), r * np.sin(phi), np.sin(kappa * l) / kappa],
                               atol=1e-9)


def test_small_curvature_series_is_continuous():
    l = 400.0
    ks = np.array([0.0, 1e-12, 1e-9, 1e-7, 2.4e-7, 2.6e-7, 1e-6, 1e-5])
    q = np.stack([np.full_like(ks, l), ks, np.zeros_like(ks)], axis=-1)
    R, p = segment_transform(q)
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(p))
    # the closed form in a cancellation-free way where it is defined, its limit at k = 0
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(ks > 0, 2 * np.sin(ks * l / 2) ** 2 / ks, 0.0)
        z = np.where(ks > 0, np.sin(ks * l) / ks, l)
    np.testing.assert_allclose(p[:, 0], x, rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(p[:, 2], z, rtol=1e-12)
    assert np.all(np.diff(p[:, 0]) >= 0)


def test_muscle_lengths_round_trip_through_design_formula():
    rng = np.random.default_rng(0)
    d = 25.0
    e = DEFAULT_ARM.muscle_unit_vectors()[0]
    q = np.column_stack([rng.uniform(350, 410, 50), rng.uniform(-3e-3, 3e-3, (50, 2))])
    back = pcc_from_lengths(muscle_lengths(q, d, e), d)
    np.testing.assert_allclose(back, q, rtol=1e-10, atol=1e-13)


def test_chain_composes_segments_by_matrix_product():
    q = np.array([[[395.0, 1e-3, -5e-4], [390.0, -2e-3, 1e-3]]])
    R, x = physics.chain_poses(q, DEFAULT_ARM)
    R1, p1 = segment_transform(q[0, 0])
    R2, p2 = segment_transform(q[0, 1])
    Rb = DEFAULT_ARM.base_rotation()
    base = np.array(DEFAULT_ARM.base_mm)
    np.testing.assert_allclose(x[0, 0], Rb @ p1 + base, atol=1e-9)
    np.testing.assert_allclose(x[0, 1], Rb @ (p1 + R1 @ p2) + base, atol=1e-9)
    np.testing.assert_allclose(R[0, 1], Rb @ R1 @ R2 @ Rb.T, atol=1e-12)


def test_euler_angles_round_trip():
    rng = np.random.default_rng(1)
    for roll, pitch, yaw in rng.uniform(-80, 80, (20, 3)):
        r, p, y = np.deg2rad([roll, pitch, yaw])
        Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
        R = Rz(y) @ Ry(p) @ Rx
        np.testing.assert_allclose(physics.euler_zyx_deg(R), [roll, pitch, yaw], atol=1e-9)


# ---------------------------------------------------------------- force map
def test_force_map_reproduces_the_measured_table():
    fm = DEFAULT_ARM.force_map
    for i, p in enumerate(DMSP10_PRESSURES_KPA):
        for j, c in enumerate(DMSP10_CONTRACTION_PCT):
            if c >= DMSP10_FREE_CONTRACTION_PCT[i]:
                continue
            f, _ = fm(np.array(p), np.array(c / 100))
            assert f == pytest.approx(DMSP10_FORCE_N[i][j], abs=1e-9), (p, c)


def test_no_force_below_threshold_and_slack_muscles_pull_nothing():
    fm = DEFAULT_ARM.force_map
    c = np.linspace(0.0, 0.25, 26)
    for p in (0.0, 30.0, 54.9):
        f, df = fm(np.full_like(c, p), c)
        assert np.all(f == 0) and np.all(df == 0)
    f, _ = fm(np.full_like(c, 441.0), c)
    assert np.all(f[c >= 0.16] == 0)  # beyond the free contraction: slack
    assert np.all(f[c < 0.16] > 0)


def test_force_map_is_monotone_and_never_pushes():
    fm = DEFAULT_ARM.force_map
    p = np.linspace(0, 600, 301)[:, None]
    c = np.linspace(-0.03, 0.25, 141)[None, :]
    f, df = fm(p, c)
    assert np.all(f >= 0)
    assert np.all(np.diff(f, axis=0) >= -1e-9)  # more pressure, more force
    assert np.all(np.diff(f, axis=1) <= 1e-9)  # more contraction, less force
    assert np.all(df <= 0)


def test_force_derivative_matches_finite_difference():
    fm = DEFAULT_ARM.force_map
    rng = np.random.default_rng(2)
    p = rng.uniform(60, 600, 200)
    c = rng.uniform(-0.02, 0.2, 200)
    h = 1e-7
    f, df = fm(p, c)
    fd = (fm(p, c + h)[0] - fm(p, c - h)[0]) / (2 * h)
    smooth = np.abs(fd - df) < 1e-3 * (1 + np.abs(df))
    assert smooth.mean() > 0.97  # equal except right at the table's kinks


# ---------------------------------------------------------------- equilibrium
def _bend(q: np.ndarray) -> np.ndarray:
    """Bend angle (deg) of each segment."""
    return np.rad2deg(np.linalg.norm(q[..., 1:], axis=-1) * q[..., 0])


@pytest.mark.parametrize("level", [100.0, 260.0, 500.0])
def test_equal_pressures_in_one_segment_do_not_bend_it(level):
    for seg in (0, 1):
        P = np.zeros((1, 6))
        P[0, 3 * seg:3 * seg + 3] = level
        q, info = equilibrium_configs(P)
        assert info.converged
        assert _bend(q)[0, seg] < 1e-6
        rest = equilibrium_poses(np.zeros((1, 6)))
        pose = equilibrium_poses(P)
        np.testing.assert_allclose(pose[0, :, :2], rest[0, :, :2], atol=1e-6)  # no sideways
        if level > DEFAULT_ARM.force_map.threshold_kpa:
            assert q[0, seg, 0] < DEFAULT_ARM.segment_length_mm - 1  # it shortens instead


def test_bending_follows_the_pressurised_muscle():
    e = DEFAULT_ARM.muscle_unit_vectors()
    rest = equilibrium_poses(np.zeros((1, 6)))[0]
    for j in range(6):
        seg, m = divmod(j, 3)
        P = np.zeros((1, 6))
        P[0, j] = 400.0
        q, _ = equilibrium_configs(P)
        u = q[0, seg, 1:]
        # the curvature vector points at the muscle: the segment bends toward it
        cosang = u @ e[seg, m] / np.linalg.norm(u)
        assert cosang > np.cos(np.deg2rad(0.5))
        assert _bend(q)[0, seg] > 15.0
        if seg == 0:
            # tip 1 moves toward the muscle's side (the hanging base flips y)
            d = equilibrium_poses(P)[0, 0, :2] - rest[0, :2]
            side = np.array([e[0, m, 0], -e[0, m, 1]])
            assert d @ side / np.linalg.norm(d) > 0.999


def test_single_muscle_bend_is_substantial_and_workspace_spans_hundreds_of_mm():
    q, _ = equilibrium_configs(np.array([[500.0, 0, 0, 0, 0, 0]]))
    assert 20.0 < _bend(q)[0, 0] < 60.0
    corners = np.array(list(itertools.product([0.0, 500.0], repeat=6)))
    x = equilibrium_poses(corners)[:, 1, :3]
    span = x.max(axis=0) - x.min(axis=0)
    assert span[0] > 300 and span[1] > 300 and span[2] > 50


def test_response_is_monotone_along_a_single_muscle_ray():
    s = np.linspace(0, 500, 126)
    for j in range(6):
        P = np.zeros((s.size, 6))
        P[:, j] = s
        q, _ = equilibrium_configs(P)
        pose = equilibrium_poses(P)
        bend = _bend(q)[:, j // 3]
        assert np.all(np.diff(bend) >= -1e-9)
        dist = np.linalg.norm(pose[:, 1, :3] - pose[0, 1, :3], axis=1)
        assert np.all(np.diff(dist) >= -1e-6)
        assert dist[-1] > 100


def test_equal_pressure_ray_shortens_monotonically():
    s = np.linspace(0, 500, 101)
    q, _ = equilibrium_configs(np.repeat(s[:, None], 6, axis=1))
    assert np.all(np.diff(q[:, :, 0], axis=0) <= 1e-9)
    assert q[-1, 0, 0] < 0.95 * DEFAULT_ARM.segment_length_mm


@settings(max_examples=40, deadline=None)
@given(base=st.lists(st.floats(0, 500), min_size=6, max_size=6), j=st.integers(0, 5),
       lo=st.floats(0, 500), hi=st.floats(0, 500))
def test_more_pressure_in_a_muscle_bends_its_segment_more_toward_it(base, j, lo, hi):
    lo, hi = min(lo, hi), max(lo, hi)
    P = np.array([base, base], float)
    P[0, j], P[1, j] = lo, hi
    q, info = equilibrium_configs(P)
    assert info.converged
    seg, m = divmod(j, 3)
    e = DEFAULT_ARM.muscle_unit_vectors()[seg, m]
    toward = q[:, seg, 1:] @ e
    assert toward[1] >= toward[0] - 1e-9


@settings(max_examples=25, deadline=None)
@given(p=st.lists(st.floats(0, 500), min_size=3, max_size=3))
def test_rotating_the_pressures_rotates_the_pose(p):
    """Symmetry: permuting segment 1's pressures by one muscle rotates the arm by 120 deg."""
    P = np.array([[p[0], p[1], p[2], 0, 0, 0], [p[2], p[0], p[1], 0, 0, 0]])
    q, _ = equilibrium_configs(P)
    u0, u1 = q[0, 0, 1:], q[1, 0, 1:]
    a = np.deg2rad(120.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(u1, rot @ u0, atol=1e-9)
    assert q[1, 0, 0] == pytest.approx(q[0, 0, 0], abs=1e-7)


def test_equilibrium_balances_forces_and_is_unique():
    rng = np.random.default_rng(5)
    P = rng.uniform(0, 500, (500, 6))
    q, info = equilibrium_configs(P)
    assert info.converged
    arm = DEFAULT_ARM
    grad, _ = physics._local_terms(q, P, arm, arm.muscle_unit_vectors())
    grad = grad + physics._gravity_gradient(q, arm)
    assert np.abs(grad[..., 0]).max() < 1e-5  # N
    assert np.abs(grad[..., 1:]).max() < 1e-1  # N mm per (1/mm): ~1e-9 of the bending term
    # warm-started from someone else's solution, the iteration lands on the same pose
    q2, _ = equilibrium_configs(P, q0=q[::-1].copy())
    np.testing.assert_allclose(q2, q, atol=1e-7)


def test_gravity_sags_the_hanging_arm_and_bends_the_upright_one_back():
    import dataclasses

    rest = equilibrium_configs(np.zeros((1, 6)))[0]
    assert rest[0, 0, 0] > DEFAULT_ARM.segment_length_mm  # hanging: stretched by its load
    light = dataclasses.replace(DEFAULT_ARM, plate_mass_kg=(0.0, 0.0))
    P = np.array([[450.0, 0, 0, 0, 0, 0]])
    bend_heavy = _bend(equilibrium_configs(P)[0])[0, 0]
    bend_light = _bend(equilibrium_configs(P, light)[0])[0, 0]
    assert bend_heavy < bend_light  # gravity resists lifting the distal mass sideways


def test_equilibrium_poses_is_fast_and_batched(monkeypatch):
    """What makes thousands of equilibria cheap is the batch: each Newton iteration is one
    array operation over all of them, so the work counted in iterations (the gravity
    gradient's calls) is that of one equilibrium, not 4096 times it. A count, not a CPU-time
    bound (a loaded machine changes the one, never the other)."""
    from scp.rig import physics

    calls: list[int] = []
    gradient = physics._gravity_gradient

    def counted(q, *a, **kw):
        calls.append(len(q))
        return gradient(q, *a, **kw)

    monkeypatch.setattr(physics, "_gravity_gradient", counted)
    rng = np.random.default_rng(6)
    P = rng.uniform(0, 500, (4096, 6))
    poses = equilibrium_poses(P)
    assert poses.shape == (4096, 2, 6)
    assert np.all(np.isfinite(poses))
    batched = len(calls)
    calls.clear()
    for p in P[:8]:                     # one at a time: as many iterations each
        equilibrium_poses(p[None])
    one = max(1, len(calls) // 8)
    assert 0 < batched <= 4 * one + 10, (batched, one)
    assert max(calls) <= 4096


@pytest.mark.parametrize("mounting", ["hanging", "upright"])
def test_gravity_gradient_matches_finite_differences_of_the_potential(mounting):
    import dataclasses

    arm = dataclasses.replace(DEFAULT_ARM, mounting=mounting)
    rng = np.random.default_rng(7)
    q = np.zeros((100, 2, 3))
    q[..., 0] = rng.uniform(350, 410, (100, 2))
    q[..., 1:] = rng.uniform(-3e-3, 3e-3, (100, 2, 2))
    q[:5, :, 1:] = 0.0  # straight
    q[5:10, :, 1:] *= 1e-4  # nearly straight: the series branch

    def potential(q):
        g = arm.gravity_in_base()
        m1, m2 = arm.plate_mass_kg
        R1, p1 = segment_transform(q[:, 0])
        _, p2 = segment_transform(q[:, 1])
        return -(m1 + m2) * (p1 @ g) - m2 * (np.einsum("nij,nj->ni", R1, p2) @ g)

    grad = physics._gravity_gradient(q, arm)
    for s in range(2):
        for k, h in enumerate((1e-4, 1e-8, 1e-8)):
            d = np.zeros((2, 3))
            d[s, k] = h
            fd = (potential(q + d) - potential(q - d)) / (2 * h)
            np.testing.assert_allclose(grad[:, s, k], fd, atol=1e-3, rtol=1e-6)
    np.testing.assert_array_equal(grad[:5, :, 1:], 0.0)  # no sideways pull on a straight arm


def test_shape_function_branches_agree_with_the_elementwise_choice():
    # the fast paths (all series, all closed form) give the values of the mixed path
    from scp.rig.physics import _shape_functions

    t2 = np.array([0.0, 1e-6, 5e-5, 2e-4, 0.01, 0.3, 1.2]) ** 2
    mixed = _shape_functions(t2)
    for part in (t2[t2 < 1e-4], t2[t2 >= 1e-4]):
        sub = _shape_functions(part)
        idx = np.isin(t2, part)
        for a, b in zip(sub, mixed, strict=True):
            np.testing.assert_array_equal(a, b[idx])


@pytest.mark.parametrize("mounting", ["hanging", "upright"])
def test_chain_poses_sign_flip_path_equals_the_rotation_products(mounting):
    import dataclasses

    from scp.rig.physics import DEFAULT_ARM, _segment, chain_poses

    arm = dataclasses.replace(DEFAULT_ARM, mounting=mounting)
    rng = np.random.default_rng(3)
    q = np.empty((50, 2, 3))
    q[..., 0] = rng.uniform(380, 400, (50, 2))
    q[..., 1:] = rng.normal(scale=1e-3, size=(50, 2, 2))
    R, x = chain_poses(q, arm)
    Rs, ps = _segment(q)
    Rb = arm.base_rotation()
    x2 = ps[:, 0] + np.einsum("nij,nj->ni", Rs[:, 0], ps[:, 1])
    np.testing.assert_allclose(x[:, 1], x2 @ Rb.T + np.asarray(arm.base_mm), atol=1e-9)
    np.testing.assert_allclose(R[:, 1], Rb @ (Rs[:, 0] @ Rs[:, 1]) @ Rb.T, atol=1e-12)
