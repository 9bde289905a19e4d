"""Tip Jacobians and design gradients against central finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close, tube

import cannula_jax as cj


def _helical_robot():
    return cj.Robot(
        [
            tube(od=1.0e-3, id_=0.8e-3, E=60e9, length=0.22, precurvature=cj.Helix(12.0, 5.0, 0.1)),
            tube(od=1.4e-3, id_=1.2e-3, E=60e9, length=0.16, precurvature=cj.Arc(6.0, 0.1)),
        ]
    )


@pytest.fixture(scope="module")
def helical_robot():
    return _helical_robot()


@pytest.fixture(scope="module")
def pose_fn():
    # One compiled forward solve per robot structure (robots are arguments, not constants).
    @eqx.filter_jit
    def pose(robot, q, guess):
        # Warm-started from the equilibrium being differentiated: the same branch.
        n = robot.num_tubes
        sol = cj.solve(robot, q[:n], q[n:], initial_guess=guess, throw=False, branch="nearest")
        return sol.tip_position, sol.tip_rotation, sol.converged

    return pose


def _central_differences(pose, robot, q, h):
    """Central differences of the tip position and of the tip frame (as omega)."""
    n = robot.num_tubes
    guess = cj.solve(robot, q[:n], q[n:]).base_twist_rate
    _, R, _ = pose(robot, q, guess)
    columns = []
    for j in range(q.shape[0]):
        p_plus, R_plus, ok_plus = pose(robot, q.at[j].add(h), guess)
        p_minus, R_minus, ok_minus = pose(robot, q.at[j].add(-h), guess)
        assert bool(ok_plus) and bool(ok_minus)
        W = (R_plus - R_minus) / (2 * h) @ R.T
        omega = 0.5 * jnp.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
        columns.append(jnp.concatenate([(p_plus - p_minus) / (2 * h), omega]))
    return np.stack([np.asarray(c) for c in columns], axis=1)


CONFIGURATIONS = [
    # (robot, rotation, translation). None has two cut points (tube tips, starts of curved
    # parts) coinciding: there the tip is only one-sided differentiable in beta.
    ("test", [0.4, -1.3, 2.0], [-0.12, -0.10, -0.08]),  # the published reference pose
    ("test", [2.5, 0.3, -0.7], [-0.155, -0.11, -0.05]),  # staggered, all tubes moved
    ("test", [-1.0, 1.2, 0.1], [-0.21, -0.17, -0.11]),  # tubes mostly withdrawn
    ("test", [0.2, 0.9, -2.2], [-0.06, -0.04, -0.02]),  # tubes far out, curved parts exposed
    # The helical robot compiles its own programs (~40 s): run with -m slow.
    pytest.param("helix", [0.3, -0.8], [-0.08, -0.03], marks=pytest.mark.slow),  # inner helix
    pytest.param("helix", [2.0, 0.5], [-0.02, -0.01], marks=pytest.mark.slow),  # helix exposed
]


@pytest.mark.parametrize("which, rotation, translation", CONFIGURATIONS)
def test_tip_jacobian_matches_central_differences(
    test_robot, helical_robot, pose_fn, which, rotation, translation
):
    robot = test_robot if which == "test" else helical_robot
    J, sol = cj.tip_jacobian(
        robot, jnp.asarray(rotation), jnp.asarray(translation), return_solution=True
    )
    assert J.shape == (6, 2 * robot.num_tubes)
    assert bool(sol.converged)
    q = jnp.concatenate([jnp.asarray(rotation), jnp.asarray(translation)])
    fd = _central_differences(pose_fn, robot, q, h=1e-6)
    # Relative to each column's size (rad and m columns have different units).
    scale = np.max(np.abs(fd), axis=0)
    error = np.max(np.abs(np.asarray(J) - fd), axis=0) / scale
    assert np.all(error < 1e-6), f"relative error per column {error}"


def test_jacobian_is_finite_at_and_near_a_tube_end_passing_a_curvature_transition(
    test_robot, pose_fn
):
    # beta = (-0.14, -0.10, -0.08): tube 3's tip (s = 0.05) sits exactly where tube 1's
    # curved part begins (its 0.19 m straight part ends at s = 0.05). Move tube 3 by eps.
    rotation = jnp.array([0.5, -0.4, 1.1])
    for eps in (0.0, 1e-9, -1e-9, 1e-4, -1e-4):
        translation = jnp.array([-0.14, -0.10, -0.08 + eps])
        J = cj.tip_jacobian(test_robot, rotation, translation)
        assert np.all(np.isfinite(np.asarray(J))), f"non-finite Jacobian at eps={eps}"
        if abs(eps) > 1e-6:
            # Away from the crossing by 100 steps: central differences are valid there.
            q = jnp.concatenate([rotation, translation])
            fd = _central_differences(pose_fn, test_robot, q, h=1e-6)
            scale = np.max(np.abs(fd), axis=0)
            error = np.max(np.abs(np.asarray(J) - fd), axis=0) / scale
            assert np.all(error < 1e-6), f"eps={eps}: relative error per column {error}"


def test_failed_solve_gives_a_nan_jacobian_that_is_flagged(test_robot):
    # One Newton step cannot reach a tolerance of 1e-20 (below float64's resolution) from
    # the start, however good the start (the first one is polished on a coarse grid).
    hopeless = dict(max_steps=1, rtol=1e-20, atol=1e-20)
    J, sol = cj.tip_jacobian(
        test_robot,
        jnp.array([0.4, -1.3, 2.0]),
        jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION),
        **hopeless,
        return_solution=True,
    )
    assert not bool(sol.converged)
    assert np.all(np.isnan(np.asarray(J)))
    with pytest.raises(cj.ConvergenceError):
        cj.tip_jacobian(
            test_robot,
            jnp.array([0.4, -1.3, 2.0]),
            jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION),
            **hopeless,
            throw=True,
        )


def test_invalid_actuation_is_rejected_with_the_tube_named(test_robot):
    with pytest.raises(ValueError, match="tube 1"):
        cj.tip_jacobian(test_robot, jnp.zeros(3), jnp.array([-0.05, -0.10, -0.08]))
    with pytest.raises(ValueError, match="shape"):
        cj.tip_jacobian(test_robot, jnp.zeros(2), jnp.zeros(3))


@pytest.mark.slow  # vmap == loop is tested for solve (test_api); IK vmaps tip_jacobian
def test_vmap_of_tip_jacobian_matches_a_python_loop(test_robot):
    rotations = jnp.array([[0.4, -1.3, 2.0], [0.1, 0.2, 0.3], [0.1, 0.2, 0.3]])
    translations = jnp.array([[-0.12, -0.10, -0.08], [-0.15, -0.11, -0.07], [-0.05, -0.1, -0.08]])
    # The last element is invalid (tube 1's base in front of tube 2's): flagged, NaN.
    batch, sols = jax.vmap(
        lambda a, b: cj.tip_jacobian(test_robot, a, b, return_solution=True, branch="nearest")
    )(rotations, translations)
    assert list(np.asarray(sols.converged)) == [True, True, False]
    assert np.all(np.isnan(np.asarray(batch[2])))
    for k in range(2):
        one = cj.tip_jacobian(test_robot, rotations[k], translations[k], branch="nearest")
        assert_close(f"J[{k}]", batch[k], one, atol=1e-10)


# --- design gradients -------------------------------------------------------------------

DESIGN = ("curvature of tube 1", "length of tube 2", "Young's modulus of tube 3", "OD of tube 1")
STEPS = (1e-4, 1e-6, 1e5, 1e-9)


def _with_design(robot, x):
    robot = eqx.tree_at(lambda r: r.tubes[0].precurvature.curvatures, robot, x[0][None])
    robot = eqx.tree_at(lambda r: r.tubes[1].length, robot, x[1])
    robot = eqx.tree_at(lambda r: r.tubes[2].youngs_modulus, robot, x[2])
    return eqx.tree_at(lambda r: r.tubes[0].outer_diameter, robot, x[3])


DESIGN_ROTATION = jnp.array([0.4, -1.3, 2.0])
DESIGN_TRANSLATION = jnp.array([-0.12, -0.10, -0.08])
#: The weights of the scalar differentiated: tip x, y, z, energy, stability margin.
WEIGHTS = jnp.array([1.0, 2.0, 3.0, 10.0, 1e-3])


@eqx.filter_jit
def _design_outputs(robot, x, q):
    # The tip, the energy and the stability margin of the Solution.
    sol = cj.solve(_with_design(robot, x), q[:3], q[3:], throw=False, branch="nearest")
    return jnp.concatenate([sol.tip_position, sol.energy[None], sol.stability_margin[None]])


@pytest.fixture(scope="module")
def reverse(test_robot):
    # One reverse-mode program (solve's implicit adjoint, the closing pass, the margin's
    # tangent pass) serves both tests below: d(outputs)/d(design, actuation).
    x = jnp.array([25.0, 0.20, 65e9, 0.92e-3])
    q = jnp.concatenate([DESIGN_ROTATION, DESIGN_TRANSLATION])
    by_design, by_actuation = eqx.filter_jit(jax.jacrev(_design_outputs, argnums=(1, 2)))(
        test_robot, x, q
    )
    return x, q, np.asarray(by_design), np.asarray(by_actuation)


def test_design_gradients_match_central_differences(test_robot, reverse):
    x, q, by_design, _ = reverse
    grad = np.asarray(WEIGHTS) @ by_design
    scalar = lambda x: WEIGHTS @ _design_outputs(test_robot, x, q)  # noqa: E731
    for k, (name, h) in enumerate(zip(DESIGN, STEPS)):
        fd = (scalar(x.at[k].add(h)) - scalar(x.at[k].add(-h))) / (2 * h)
        assert abs(grad[k] - float(fd)) <= 1e-5 * abs(float(fd)), (name, grad[k], float(fd))
        assert abs(grad[k]) > 0, name


def test_jacrev_of_solve_agrees_with_tip_jacobian(test_robot, reverse):
    # Reverse mode through solve's implicit adjoint against tip_jacobian's forward-mode
    # implicit differentiation (jacfwd = jacrev for solve itself is tested in test_api).
    x, q, _, by_actuation = reverse
    J = cj.tip_jacobian(_with_design(test_robot, x), q[:3], q[3:])
    assert_close("tip_jacobian rows 0-2", J[:3], by_actuation[:3], atol=1e-10)
