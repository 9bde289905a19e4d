"""solve_batch gives the equilibria of solve, element by element."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close, tube

import cannula_jax as cj


@pytest.fixture(scope="module")
def batch(test_robot):
    rng = np.random.default_rng(3)
    rotations = rng.uniform(-np.pi, np.pi, (8, 3))
    translations = np.tile(cj.examples.TEST_ROBOT_TRANSLATION, (8, 1))
    translations[1] = [-0.14, -0.11, -0.06]
    translations[5] = [-0.05, -0.10, -0.08]  # invalid: tube 1's base in front of tube 2's
    return rotations, translations, cj.solve_batch(test_robot, rotations, translations)


def test_solve_batch_matches_solve(test_robot, batch):
    rotations, translations, out = batch
    for k in range(8):
        if k == 5:
            continue
        one = cj.solve(
            test_robot, jnp.asarray(rotations[k]), jnp.asarray(translations[k]), throw=False
        )
        assert bool(one.converged) == bool(out.converged[k])
        assert bool(one.stable) == bool(out.stable[k])
        assert_close("tip_position", out.tip_position[k], one.tip_position, atol=1e-9)
        assert_close("tip_rotation", out.tip_rotation[k], one.tip_rotation, atol=1e-8)
        assert_close("base_torque", out.base_torque[k], one.base_torque, atol=1e-9)
        assert_close("energy", out.energy[k], one.energy, atol=1e-12, rtol=1e-8)
        assert_close("stability_margin", out.stability_margin[k], one.stability_margin, atol=1e-8)


def test_solve_batch_flags_an_invalid_element(batch):
    _, _, out = batch
    assert not bool(out.converged[5])
    assert int(out.result._value[5]) == int(cj.RESULTS.invalid_actuation._value)
    assert np.all(np.isnan(np.asarray(out.tip_position[5])))
    assert bool(jnp.all(jnp.delete(out.converged, 5)))


@pytest.mark.slow  # duplicated by a faster test; run with -m slow
def test_solve_batch_newton_jacobian_is_the_derivative_of_the_residual(test_robot):
    # The variational equations stepped with the tableau must equal forward-mode autodiff
    # of the same discrete residual.
    from cannula_jax import _batched as b, _shooting

    integrator = cj.FixedSteps().for_robot(test_robot)
    rotation = jnp.array([0.3, -1.2, 2.0])
    translation = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    secs = _shooting.stacked_sections(test_robot, translation)
    field = b._Field(test_robot, translation)

    def residual_and_jacobian(zeta):
        _, state, tangents = b._start(field, test_robot, rotation, translation, list(zeta))
        active = jnp.ones(secs.lower.shape, bool)
        (end, tangents_end), _ = b._integrate(
            integrator, field.variational, (state, tangents), secs, active
        )
        r, J = b._residual_jacobian(field, tangents_end, end[2])
        return jnp.stack(r), jnp.array([[x for x in row] for row in J])

    zeta = jnp.array([1.5, -0.7, 0.4])
    r, J = residual_and_jacobian(zeta)
    J_ad = jax.jacfwd(lambda z: residual_and_jacobian(z)[0])(zeta)
    assert_close("jacobian", J, J_ad, atol=1e-10, rtol=1e-9)
    # and the residual is the one solve uses
    args = (test_robot, rotation, translation, integrator, secs)
    assert_close("residual", r, _shooting.residual(zeta, args), atol=1e-12)


def test_rigid_guess_of_every_start_from_two_coefficient_matrices(test_robot):
    # The torsionally rigid guess is sum_j A_ij sin(psi_j - psi_i) + B_ij cos(...) at the base;
    # it must equal the rigid field integrated by `solve` (exactly without torsion, to the
    # integration error with a helix), at any base rotation.
    from cannula_jax import _batched as b, _shooting

    helix = cj.Robot(
        [
            tube(
                0.9e-3, 0.7e-3, 60e9, 0.33, 0.2, cj.Helix(curvature=12.0, torsion=5.0, start=0.12)
            ),
            tube(1.3e-3, 1.1e-3, 60e9, 0.33, 0.14, cj.Arc(curvature=8.0, start=0.09)),
        ]
    )
    cases = [
        (test_robot, cj.examples.TEST_ROBOT_TRANSLATION, cj.FixedSteps(), 1e-12),
        (helix, np.array([-0.05, -0.02]), cj.FixedSteps(steps=48), 1e-9),
    ]
    rng = np.random.default_rng(0)
    for robot, translation, integrator, tol in cases:
        integrator = integrator.for_robot(robot)
        translation = jnp.asarray(translation)
        secs = _shooting.stacked_sections(robot, translation)
        active = jnp.ones(secs.lower.shape, bool)
        A, B = b._guess_coefficients(robot, translation, secs, integrator, active)
        for rotation in rng.uniform(-np.pi, np.pi, (4, robot.num_tubes)):
            rotation = jnp.asarray(rotation)
            expected = _shooting.rigid_guess(robot, rotation, translation, integrator, secs)
            got = b._guess(robot, rotation, translation, A, B)
            assert_close("rigid guess", got, expected, atol=tol * float(jnp.max(jnp.abs(expected))))
