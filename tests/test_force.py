"""Deflection-based force sensing (`cj.estimate_tip_force`).

Every measurement is synthetic: the loaded model solved with a known wrench
(`cj.solve(..., tip_force=f, tip_moment=l)`) on the 3-tube test robot, plus Gaussian
noise drawn here. The expectations are the known wrench, the identity (for errors
whitened by the reported covariance) with chi-square sampling bounds, and finite
differences of the map from measurement to estimate; never the code's own output.

Compiles (the expensive part here): one loaded `solve` (shared with the estimator's
start) and one estimator program, which serves every setting (orientation measured or
not, moment estimated or not: see `cannula_jax._force._estimate`); every test reuses them
(same robot structure and keywords, numbers as arrays). Only the `slow` vmap test
compiles a third.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import gaussian_spread_statistics, rotation_from_vector
from scipy.stats import chi2

import cannula_jax as cj

ROTATION = np.array([0.4, -1.3, 2.0])
TRANSLATION = cj.examples.TEST_ROBOT_TRANSLATION
#: Known tip forces, N (world frame): tens of mN deflect the test robot's tip by mm.
FORCES = np.array([[0.03, -0.02, 0.01], [-0.05, 0.01, 0.0], [0.0, 0.04, -0.02], [0.01, 0.01, 0.03]])
SIGMA = 1e-4  # position noise, m (a good optical tracker)
SPREAD_SIGMA = 2e-5  # for the spread over draws: small enough that the model is linear over it
DRAWS = 200
P999_3 = chi2.ppf(0.999, 3)


@pytest.fixture(scope="module")
def robot():
    return cj.examples.three_tube_test_robot()


@pytest.fixture(scope="module")
def truth(robot):
    """`truth(f, l)`: the loaded equilibrium under a known wrench (memoised)."""
    cache = {}

    def solve(force, moment=np.zeros(3)):
        key = (tuple(np.round(force, 12)), tuple(np.round(moment, 12)))
        if key not in cache:
            cache[key] = cj.solve(
                robot,
                ROTATION,
                TRANSLATION,
                tip_force=jnp.asarray(force),
                tip_moment=jnp.asarray(moment),
            )
        return cache[key]

    return solve


def estimate(robot, z, **kwargs):
    kwargs.setdefault("noise", SIGMA)
    return cj.estimate_tip_force(robot, ROTATION, TRANSLATION, z, **kwargs)


def test_exact_measurement_recovers_the_force(robot, truth):
    # A tiny nominal noise, so that the weak prior's pull, (sigma / (C sigma_prior))^2
    # relative, is far below the tolerance.
    for force in FORCES:
        est = estimate(robot, truth(force).tip_position, noise=1e-6)
        assert bool(est.converged), est.message
        error = np.linalg.norm(np.asarray(est.tip_force) - force) / np.linalg.norm(force)
        assert error <= 1e-6, f"force {force}: relative error {error:.2e}"
        np.testing.assert_array_equal(est.tip_moment, np.zeros(3))
        assert est.covariance.shape == (3, 3) and est.residual.shape == (3,)
        assert np.max(np.abs(est.residual)) <= 1e-9


def test_noisy_forces_are_recovered_within_their_standard_deviation(robot, truth):
    rng = np.random.default_rng(0)
    for force in FORCES:
        z = np.asarray(truth(force).tip_position) + SIGMA * rng.standard_normal(3)
        est = estimate(robot, z)
        assert bool(est.converged), est.message
        error = np.asarray(est.tip_force) - force
        in_sd = error / np.asarray(est.standard_deviation)
        mahalanobis2 = error @ np.linalg.solve(np.asarray(est.covariance), error)
        assert np.all(np.abs(in_sd) <= 4.0), f"force {force}: errors {in_sd} sd"
        assert mahalanobis2 <= P999_3, f"force {force}: Mahalanobis^2 {mahalanobis2:.2f}"
        # The residual is model minus measurement, and the fitted model explains z.
        np.testing.assert_allclose(est.residual, est.solution.tip_position - z, atol=1e-15)


@pytest.fixture(scope="module")
def draws(robot, truth):
    """DRAWS noisy measurements of one loaded tip, estimated one by one (the compiled
    single estimator; `test_vmap_matches_a_loop` checks vmap against it)."""
    force = FORCES[0]
    rng = np.random.default_rng(2)
    tip = np.asarray(truth(force).tip_position)
    zs = tip + SPREAD_SIGMA * rng.standard_normal((DRAWS, 3))
    estimates = [estimate(robot, z, noise=SPREAD_SIGMA) for z in zs]
    return force, tip, zs, estimates


@pytest.mark.slow  # ~65 s; by default the covariance is checked as the linear response
def test_covariance_matches_the_spread_over_repeated_draws(robot, draws):
    force, tip, _, estimates = draws
    assert all(bool(e.converged) for e in estimates)
    errors = np.array([np.asarray(e.tip_force) for e in estimates]) - force
    # The covariance the estimator reports at the truth (the exact measurement, same
    # noise model): what the spread over draws should be, to first order in the noise.
    reference = np.asarray(estimate(robot, tip, noise=SPREAD_SIGMA).covariance)
    mean_stat, cov_stat, S = gaussian_spread_statistics(errors, reference)
    assert mean_stat <= P999_3, f"bias: N |mean|^2 = {mean_stat:.2f} (whitened)"
    assert cov_stat <= chi2.ppf(0.999, 6), (
        f"whitened sample covariance {np.round(S, 3)} (statistic {cov_stat:.2f})"
    )
    # Each draw reports nearly the covariance at the truth (20 um of noise on mm of
    # deflection: the model is close to linear over the spread).
    for e in estimates[:10]:
        np.testing.assert_allclose(e.covariance, reference, rtol=0.05, atol=0.0)


def test_covariance_is_the_linear_response_of_the_estimate(robot, truth):
    # G = d(estimate)/d(measurement) by central differences; to first order the spread
    # of the estimate over draws is G Sigma G^T, which for the MAP estimate equals
    # H^-1 - H^-1 P^-1 H^-1 with H^-1 the reported covariance and P the prior (1 N).
    tip = np.asarray(truth(FORCES[1]).tip_position)
    h = 1e-5
    columns = []
    for j in range(3):
        dz = np.zeros(3)
        dz[j] = h
        plus = np.asarray(estimate(robot, tip + dz).tip_force)
        minus = np.asarray(estimate(robot, tip - dz).tip_force)
        columns.append((plus - minus) / (2 * h))
    G = np.stack(columns, axis=1)
    K = np.asarray(estimate(robot, tip).covariance)
    prior_precision = np.eye(3) / cj._force.DEFAULT_PRIOR[0] ** 2
    expected = K - K @ prior_precision @ K
    np.testing.assert_allclose(G @ (SIGMA**2 * np.eye(3)) @ G.T, expected, rtol=1e-4)


def test_iteration_cap_is_a_status_not_an_error(robot, truth):
    z = truth(FORCES[2]).tip_position
    capped = estimate(robot, z, max_iterations=0)
    assert not bool(capped.converged)
    assert capped.status == cj.FORCE_RESULTS.max_iterations_reached
    assert int(capped.num_iterations) == 0
    np.testing.assert_array_equal(capped.tip_force, np.zeros(3))  # the prior mean
    one = estimate(robot, z, max_iterations=1)
    assert int(one.num_iterations) == 1 and not bool(one.converged)
    assert np.all(np.isfinite(one.covariance))


def test_a_tight_prior_wins_over_the_measurement(robot, truth):
    # A prior of 1 uN about another force: the data's precision (standard deviations of
    # mN) is negligible beside it, so the posterior is the prior. Also starts the
    # iteration away from zero (at the prior mean).
    # The tolerance is 1e-5, not the default 1e-6: the decrement cannot fall below the
    # inner solves' tip precision (Newton's 1e-10 1/m leaves about 1e-10 m, 1e-6 in units
    # of the 1e-4 m noise); it stalled at 1-3e-6 on an AMD EPYC host at XLA's lowest
    # optimisation level (the tests' setting), on the first step's optimum.
    mean = FORCES[0]
    est = estimate(robot, truth(FORCES[1]).tip_position, prior=(mean, 1e-6), tolerance=1e-5)
    assert bool(est.converged), est.message
    np.testing.assert_allclose(est.tip_force, mean, rtol=0.0, atol=3e-6)
    np.testing.assert_allclose(est.standard_deviation, 1e-6, rtol=1e-4)


def test_tracking_from_the_previous_estimate(robot, truth):
    # A stream: the robot moves a little and the force changes a little. Starting from
    # the previous estimate gives the estimate from scratch, in fewer iterations.
    previous = estimate(robot, truth(FORCES[0]).tip_position, noise=1e-6)
    moved = ROTATION + np.array([0.02, -0.01, 0.015])
    force = FORCES[0] + np.array([2e-3, -1e-3, 1e-3])
    tip = cj.solve(
        robot, moved, TRANSLATION, tip_force=jnp.asarray(force), tip_moment=jnp.zeros(3)
    ).tip_position
    scratch = cj.estimate_tip_force(robot, moved, TRANSLATION, tip, noise=1e-6)
    tracked = cj.estimate_tip_force(
        robot, moved, TRANSLATION, tip, noise=1e-6, initial_guess=previous
    )
    assert bool(scratch.converged) and bool(tracked.converged), tracked.message
    np.testing.assert_allclose(tracked.tip_force, force, rtol=1e-6)
    np.testing.assert_allclose(tracked.tip_force, scratch.tip_force, rtol=1e-8)
    assert int(tracked.num_iterations) < int(scratch.num_iterations)


# --- Orientation measured: force and moment ----------------------------------------------

WRENCH = (np.array([0.02, -0.01, 0.015]), np.array([2e-4, -1e-4, 3e-4]))
ORIENTATION_SIGMA = 1e-3  # rad


def test_orientation_measurement_recovers_force_and_moment(robot, truth):
    force, moment = WRENCH
    sol = truth(force, moment)
    exact = estimate(
        robot,
        sol.tip_position,
        measured_tip_rotation=sol.tip_rotation,
        # Nominal noises small enough that the prior's pull (about (sd / prior sd)^2,
        # force and moment being nearly collinear at the tip) is far below 1e-6.
        noise=(1e-6, 1e-7),
    )
    assert bool(exact.converged), exact.message
    assert exact.covariance.shape == (6, 6) and exact.residual.shape == (6,)
    pairs = (("force", exact.tip_force, force), ("moment", exact.tip_moment, moment))
    for name, got, want in pairs:
        error = np.linalg.norm(np.asarray(got) - want) / np.linalg.norm(want)
        assert error <= 1e-6, f"{name}: relative error {error:.2e}"

    # A noisy pose: position noise as before, orientation noise a world-frame rotation
    # vector, R_measured = exp(hat(eps)) R.
    rng = np.random.default_rng(5)
    z = np.asarray(sol.tip_position) + SIGMA * rng.standard_normal(3)
    eps = ORIENTATION_SIGMA * rng.standard_normal(3)
    R = rotation_from_vector(eps) @ np.asarray(sol.tip_rotation)
    est = estimate(robot, z, measured_tip_rotation=R, noise=(SIGMA, ORIENTATION_SIGMA))
    assert bool(est.converged), est.message
    error = np.concatenate([np.asarray(est.tip_force) - force, np.asarray(est.tip_moment) - moment])
    mahalanobis2 = error @ np.linalg.solve(np.asarray(est.covariance), error)
    assert mahalanobis2 <= chi2.ppf(0.999, 6), f"Mahalanobis^2 {mahalanobis2:.2f}"
    assert np.all(np.abs(error / np.asarray(est.standard_deviation)) <= 4.0)
    # With the orientation, the moment is determined by the data, not the prior.
    assert np.all(np.asarray(est.standard_deviation[3:]) < 0.1 * cj._force.DEFAULT_PRIOR[1])


# --- Input checks (no compile) ----------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(noise=np.ones(4)), "`noise` must be"),
        (dict(noise=-1e-4), "must be positive"),
        (dict(noise=np.array([[1e-8, 2e-8], [2e-8, 1e-8]])), "`noise` must be"),
        (dict(noise=0.0), "must be positive"),
        (dict(noise=np.diag([1e-8, 1e-8, -1e-8])), "positive definite"),
        (dict(noise=None), "`noise` is required"),
        (dict(measured_tip_rotation=np.eye(3)), "ambiguous"),
        (dict(measured_tip_rotation=np.eye(2), noise=(1e-4, 1e-3)), "measured_tip_rotation"),
        (dict(prior=np.ones(5)), "`prior` must be"),
        (dict(prior=(np.zeros(6), 1.0)), "prior mean must have shape (3,)"),
        (dict(estimate_moment=True, prior=1.0), "ambiguous"),
        (dict(noise=(1e-4, 1e-3)), "one entry per block"),
        (dict(tolerance=0.0), "`tolerance` must be positive"),
        (dict(initial_guess=np.zeros(3)), "must be a cj.ForceEstimate"),
    ],
)
def test_bad_inputs_are_value_errors_naming_the_field(robot, kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        estimate(robot, np.zeros(3), **kwargs)


def test_measured_position_shape_is_checked(robot):
    with pytest.raises(ValueError, match="measured_tip_position"):
        estimate(robot, np.zeros((5, 3)))


@pytest.mark.slow  # compiles the batched program (the rest share one)
def test_vmap_matches_a_loop(robot, draws):
    _, _, zs, estimates = draws
    batched = jax.jit(jax.vmap(lambda z: estimate(robot, z, noise=SPREAD_SIGMA)))(
        jnp.asarray(zs[:8])
    )
    for k in range(8):
        np.testing.assert_allclose(batched.tip_force[k], estimates[k].tip_force, rtol=1e-9)
        np.testing.assert_allclose(batched.covariance[k], estimates[k].covariance, rtol=1e-9)
    assert np.all(np.asarray(batched.converged))


def test_moment_from_positions_alone_is_left_to_the_prior(robot, truth):
    # Three equations for six unknowns: on the null space of the measurement Jacobian the
    # posterior precision is the prior's, so P^(1/2) Cov^-1 P^(1/2) has three unit
    # eigenvalues; the other three are 1 plus the data's precision in those units.
    force = FORCES[0]
    prior = (0.1, 1e-3)
    est = estimate(robot, truth(force).tip_position, estimate_moment=True, prior=prior)
    assert bool(est.converged), est.message
    assert est.covariance.shape == (6, 6)
    root = np.diag(np.repeat(prior, 3))
    eigenvalues = np.sort(np.linalg.eigvalsh(root @ np.linalg.inv(est.covariance) @ root))
    np.testing.assert_allclose(eigenvalues[:3], 1.0, rtol=1e-6)
    assert eigenvalues[3] > 2.0  # these data say more than the prior in every other direction
