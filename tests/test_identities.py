"""Closed forms and identities that any correct solution obeys."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close, idealised_robot, rotation_z, tube

import cannula_jax as cj
from cannula_jax._vector_field import unit_pair


def arc_tip(kappa, length, angle):
    """Tip of a planar arc of curvature kappa bending towards -y, turned by `angle`."""
    local = np.array([0.0, -(1 - np.cos(kappa * length)) / kappa, np.sin(kappa * length) / kappa])
    return rotation_z(angle) @ local


def test_single_tube_is_its_own_arc():
    kappa, length, angle = 12.0, 0.12, 0.7
    robot = cj.Robot([tube(length=length, precurvature=cj.Arc(kappa))])
    sol = cj.solve(robot, jnp.array([angle]))
    assert_close("tip_position", sol.tip_position, arc_tip(kappa, length, angle), atol=5e-8)
    assert_close("base_torque", sol.base_torque, [0.0], atol=1e-12)
    # body axes: the tangent turned by kappa*L about the rotated e1
    expected_tangent = rotation_z(angle) @ np.array(
        [0.0, -np.sin(kappa * length), np.cos(kappa * length)]
    )
    assert_close("tip tangent", sol.tip_rotation[:, 2], expected_tangent, atol=5e-7)


def test_positive_curvature_bends_towards_minus_y():
    robot = cj.Robot([tube(precurvature=cj.Arc(5.0))])
    sol = cj.solve(robot, jnp.array([0.0]))
    assert float(sol.tip_position[1]) < 0
    assert abs(float(sol.tip_position[0])) < 1e-12


def test_straight_tubes_stay_straight():
    robot = cj.Robot(
        [tube(od=0.9e-3, id_=0.8e-3, length=0.3), tube(od=1.2e-3, id_=1.0e-3, length=0.2)]
    )
    sol = cj.solve(robot, jnp.array([0.4, -1.0]), jnp.array([-0.1, -0.05]))
    assert_close("position[:, :2]", sol.position[:, :2], 0.0, atol=1e-14)
    assert_close("tip_position", sol.tip_position, [0.0, 0.0, 0.2], atol=1e-12)
    assert_close("base_torque", sol.base_torque, [0.0, 0.0], atol=1e-14)


def test_aligned_tubes_give_the_stiffness_weighted_arc():
    # With equal rotations there is no torsion and the common curvature is the
    # stiffness-weighted mean sum(EI k) / sum(EI) (the paper's alpha, Eq. (3)).
    tubes = [
        tube(od=1.0e-3, id_=0.8e-3, precurvature=cj.Arc(20.0)),
        tube(od=1.4e-3, id_=1.1e-3, precurvature=cj.Arc(8.0)),
        tube(od=1.9e-3, id_=1.5e-3, precurvature=cj.Arc(4.0)),
    ]
    robot = cj.Robot(tubes)
    EI = np.array([t.bending_stiffness for t in tubes])
    kappa = np.sum(EI * np.array([20.0, 8.0, 4.0])) / np.sum(EI)
    angle = -0.9
    sol = cj.solve(robot, jnp.full(3, angle))
    assert_close("tip_position", sol.tip_position, arc_tip(kappa, 0.1, angle), atol=5e-8)
    assert_close("base_torque", sol.base_torque, np.zeros(3), atol=1e-12)


@pytest.mark.parametrize("config", [0, 1])
def test_base_torques_sum_to_zero(test_robot, config):
    rotation = [jnp.array([0.3, 2.0, -1.0]), jnp.array([-2.5, 0.4, 1.9])][config]
    translation = cj.examples.TEST_ROBOT_TRANSLATION
    sol = cj.solve(test_robot, rotation, translation)
    scale = float(jnp.max(jnp.abs(sol.base_torque)))
    assert scale > 1e-5
    assert abs(float(jnp.sum(sol.base_torque))) < 1e-10 * max(scale, 1.0)
    # torque is conserved along the backbone too (tube ends carry none)
    assert np.max(np.abs(np.asarray(jnp.sum(sol.torque, axis=1)))) < 1e-9


def test_common_rotation_rotates_the_shape_rigidly(test_robot):
    rotation = jnp.array([0.3, 2.0, -1.0])
    translation = cj.examples.TEST_ROBOT_TRANSLATION
    base = cj.solve(test_robot, rotation, translation)
    phi = 0.8
    turned = cj.solve(test_robot, rotation + phi, translation)
    Rz = rotation_z(phi)
    assert_close("position", turned.position, base.position @ Rz.T, atol=1e-10)
    assert_close("rotation", turned.rotation, Rz @ base.rotation, atol=1e-9)
    assert_close("base_torque", turned.base_torque, base.base_torque, atol=1e-10)


def _paper_eq5_torques(EI, GJ, kappa, length, theta0):
    """Base torques from the paper's Eq. (5) for fully overlapping circular tubes, solved
    with SciPy's collocation solver: theta'' = T^{-1} f(theta), theta(0) = theta0,
    theta'(L) = 0, theta_i = psi_i - psi_n."""
    scipy_integrate = pytest.importorskip("scipy.integrate")
    n = len(EI)
    S = np.sum(GJ)
    T = np.empty((n - 1, n - 1))
    for i in range(n - 1):
        for j in range(n - 1):
            T[i, j] = GJ[i] * (S - GJ[i]) / S if i == j else -GJ[i] * GJ[j] / S
    Tinv = np.linalg.inv(T)

    def f(theta_rel):
        theta = np.concatenate([theta_rel, np.zeros((1,) + theta_rel.shape[1:])])
        out = []
        for i in range(n - 1):
            acc = sum(EI[k] * kappa[k] * np.sin(theta[i] - theta[k]) for k in range(n) if k != i)
            out.append(EI[i] * kappa[i] * acc / np.sum(EI))
        return np.array(out)

    def rhs(s, x):
        return np.vstack([x[n - 1 :], Tinv @ f(x[: n - 1])])

    def bc(xa, xb):
        return np.concatenate([xa[: n - 1] - theta0, xb[n - 1 :]])

    mesh = np.linspace(0.0, length, 201)
    guess = np.zeros((2 * n - 2, mesh.size))
    guess[: n - 1] = theta0[:, None]
    out = scipy_integrate.solve_bvp(rhs, bc, mesh, guess, tol=1e-10, max_nodes=100000)
    assert out.success
    dtheta0 = out.sol(0.0)[n - 1 :]
    # theta_i' = z_i - z_n with z = m / GJ, and sum(m) = 0 gives z_n.
    z_n = -np.sum(GJ[:-1] * dtheta0) / S
    z = np.concatenate([dtheta0 + z_n, [z_n]])
    return GJ * z


def test_torques_match_scipy_on_the_papers_equation_5():
    kappas = np.array([15.0, 11.0, 7.0])
    tubes = [
        tube(od=1.2e-3, id_=1.0e-3, precurvature=cj.Arc(kappas[0])),
        tube(od=1.6e-3, id_=1.3e-3, precurvature=cj.Arc(kappas[1])),
        tube(od=2.2e-3, id_=1.8e-3, precurvature=cj.Arc(kappas[2])),
    ]
    robot = idealised_robot(tubes)
    rotation = np.array([1.1, -0.4, 0.2])
    EI = np.array([t.bending_stiffness for t in tubes])
    GJ = np.array([t.torsional_stiffness for t in tubes])
    expected = _paper_eq5_torques(EI, GJ, kappas, 0.1, rotation[:2] - rotation[2])
    sol = cj.solve(robot, jnp.asarray(rotation))
    assert_close("base_torque", sol.base_torque, expected, atol=1e-8, rtol=1e-6)


def test_defaults_stay_within_a_micrometre_on_a_long_strongly_curved_tube():
    # 250 mm bent through 6.25 rad: the step count grows with the bending angle.
    kappa, length = 25.0, 0.25
    robot = cj.Robot([tube(od=1e-3, id_=0.8e-3, length=length, precurvature=cj.Arc(kappa))])
    sol = cj.solve(robot, jnp.array([0.0]))
    assert_close("tip_position", sol.tip_position, arc_tip(kappa, length, 0.0), atol=1e-6)


def test_the_normalised_pairs_derivative_is_the_closed_form():
    # c = cos / r, s = sin / r with r^2 = cos^2 + sin^2 (the field's normalisation, whose
    # derivative is written with products): dc = dcos / r - cos (cos dcos + sin dsin) / r^3.
    cos, sin = jnp.array([1.1, -0.3, 0.02]), jnp.array([0.4, 1.2, -0.9])
    dcos, dsin = jnp.array([0.3, -0.7, 0.5]), jnp.array([-0.2, 0.1, 0.8])
    (c, s), (dc, ds) = jax.jvp(unit_pair, (cos, sin), (dcos, dsin))
    r = np.hypot(cos, sin)
    radial = (cos * dcos + sin * dsin) / r**3
    assert_close("c", c, cos / r, atol=0.0, rtol=1e-14)
    assert_close("s", s, sin / r, atol=0.0, rtol=1e-14)
    assert_close("dc", dc, dcos / r - cos * radial, atol=0.0, rtol=1e-13)
    assert_close("ds", ds, dsin / r - sin * radial, atol=0.0, rtol=1e-13)
