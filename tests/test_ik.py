"""Inverse kinematics on targets from the 3-tube test robot's own workspace."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close

import cannula_jax as cj
from cannula_jax._ik import _project_translation
from cannula_jax._robot import actuation_violations

NUM_TARGETS = 100
FEW = 12  # targets of the default tests
UNREACHABLE = np.array([[0.0, 0.0, 0.40], [0.15, 0.0, 0.02]])  # beyond the longest reach


@pytest.fixture(scope="module")
def reachable(test_robot):
    # Targets: tips of stable equilibria at quasi-random actuations (so reachable), drawn
    # with another seed than IK's own seed table.
    rotation, translation = cj.sample_actuations(test_robot, NUM_TARGETS + 20, seed=1234)
    forward = cj.solve_many(
        test_robot, rotation, translation, progress=False, chunk_size=256, branch="nearest"
    )
    keep = np.flatnonzero(forward["converged"] & forward["stable"])[:NUM_TARGETS]
    assert keep.size == NUM_TARGETS
    return forward["tip_position"][keep]


def _ik(robot, targets):
    # At XLA's optimisation level 2, not the tests' level 0: the vmapped IK runs its Newton
    # loops in lockstep, and at level 0 they ran 7x slower (measured on 14 targets: compile
    # 26 s + run 27 s at level 0, 36 s + 4 s at level 2).
    options = {**cj.compiler_options(), "xla_backend_optimization_level": 2}
    solve_all = jax.jit(
        jax.vmap(lambda p: cj.inverse_kinematics(robot, p)), compiler_options=options
    )
    return targets, solve_all(jnp.asarray(targets))


@pytest.fixture(scope="module")
def ik_run(test_robot, reachable):
    """IK on all NUM_TARGETS reachable targets (vmapped IK runs in lockstep: ~2 min)."""
    return _ik(test_robot, reachable)


@pytest.fixture(scope="module")
def ik_few(test_robot, reachable):
    """IK on the first FEW reachable targets, then the two points out of reach."""
    return _ik(test_robot, np.concatenate([reachable[:FEW], UNREACHABLE]))


@pytest.mark.slow  # ~3 min: 100 targets in lockstep; the tests below use FEW of them
def test_at_least_99_percent_of_reachable_targets_within_a_tenth_of_a_millimetre(ik_run):
    targets, result = ik_run
    success = np.asarray(result.success[:NUM_TARGETS])
    error = np.asarray(result.position_error[:NUM_TARGETS])
    iterations = np.asarray(result.num_iterations[:NUM_TARGETS])
    print(
        f"IK: {success.mean():.1%} reached 0.1 mm; median iterations "
        f"{np.median(iterations[success]):.0f}, max {iterations.max()}"
    )
    assert success.mean() >= 0.99
    assert np.all(error[success] <= 1e-4)
    status = np.asarray(result.status._value[:NUM_TARGETS])
    assert np.all(status[success] == int(cj.IK_RESULTS.successful._value))


def test_the_actuations_found_are_valid_and_reproduce_the_tip(test_robot, ik_few):
    targets, result = ik_few
    assert np.mean(np.asarray(result.success[:FEW])) >= 0.9
    for k in range(0, FEW, 2):
        if not bool(result.success[k]):
            continue
        a, b = np.asarray(result.rotation[k]), np.asarray(result.translation[k])
        assert not actuation_violations(test_robot, a, b)
        # Solved again outside IK (the robot can be bistable: IK follows one stable branch
        # by continuation, so the re-solve starts from its equilibrium, not from scratch).
        guess = result.solution.base_twist_rate[k]
        again = cj.solve(test_robot, a, b, initial_guess=guess, branch="nearest")
        assert bool(again.stable)
        assert_close("tip_position", again.tip_position, result.tip_position[k], atol=1e-9)
        assert np.linalg.norm(np.asarray(again.tip_position) - targets[k]) <= 1e-4


def test_unreachable_targets_end_with_a_status_and_the_closest_point(test_robot, ik_few):
    targets, result = ik_few
    for k in range(FEW, FEW + len(UNREACHABLE)):
        assert not bool(result.success[k])
        assert int(result.status._value[k]) == int(cj.IK_RESULTS.unreachable._value)
        a, b = np.asarray(result.rotation[k]), np.asarray(result.translation[k])
        assert not actuation_violations(test_robot, a, b)
        tip = np.asarray(result.tip_position[k])
        assert np.all(np.isfinite(tip))
        error = float(result.position_error[k])
        assert_close("position_error", error, np.linalg.norm(tip - targets[k]), atol=1e-12)
        assert error > 0.05
    # The straight-up target is beyond the fully extended robot: the closest point found
    # is about as far from the base as the robot reaches.
    assert float(jnp.linalg.norm(result.tip_position[FEW])) > 0.18


def test_translation_projection_is_the_euclidean_projection(test_robot):
    # Independent reference: SciPy's SLSQP on min |x - y|^2 subject to the constraints.
    optimize = pytest.importorskip("scipy.optimize")
    limits = cj.actuation_limits(
        test_robot, translation_limits=[[-0.2, -0.1], [-0.2, 0], [-0.2, 0]]
    )
    lengths = np.asarray(test_robot.lengths)
    constraints = [
        {"type": "ineq", "fun": lambda x: x[1] - x[0]},
        {"type": "ineq", "fun": lambda x: x[2] - x[1]},
        {"type": "ineq", "fun": lambda x: (x[0] + lengths[0]) - (x[1] + lengths[1])},
        {"type": "ineq", "fun": lambda x: (x[1] + lengths[1]) - (x[2] + lengths[2])},
        {"type": "ineq", "fun": lambda x: x[2] + lengths[2]},
        {"type": "ineq", "fun": lambda x: -x[2]},
    ]
    bounds = [(-0.2, -0.1), (-0.2, 0.0), (-0.2, 0.0)]
    rng = np.random.default_rng(2)
    for y in rng.uniform(-0.3, 0.1, size=(8, 3)):
        reference = optimize.minimize(
            lambda x: np.sum((x - y) ** 2),
            np.array([-0.15, -0.1, -0.05]),
            jac=lambda x: 2 * (x - y),
            constraints=constraints,
            bounds=bounds,
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 500},
        ).x
        projected = np.asarray(_project_translation(limits, jnp.asarray(y), sweeps=200))
        assert not actuation_violations(test_robot, np.zeros(3), projected)
        np.testing.assert_allclose(projected, reference, atol=1e-6)


def test_bad_inputs_are_rejected_with_the_field_named(test_robot):
    with pytest.raises(ValueError, match="target_position"):
        cj.inverse_kinematics(test_robot, jnp.zeros(2))
    with pytest.raises(ValueError, match="target_orientation"):
        cj.inverse_kinematics(test_robot, jnp.zeros(3), jnp.eye(2))
    with pytest.raises(ValueError, match="tolerance"):
        cj.inverse_kinematics(test_robot, jnp.zeros(3), tolerance=0.0)
    with pytest.raises(ValueError, match="initial_actuation"):
        cj.inverse_kinematics(test_robot, jnp.zeros(3), initial_actuation=jnp.zeros(5))
