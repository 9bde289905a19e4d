"""Reference equilibria from an independent NumPy/SciPy implementation."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import idealised_robot, reference_cases, reference_robot, tube

import cannula_jax as cj

# Loaded cases (tip force, tip moment or gravity) are tagged; the unloaded solver skips them.
CASES = [c for c in reference_cases() if "loaded" not in c["tags"]]


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_reference_case(case):
    robot = reference_robot(case)
    inputs = case["inputs"]
    sol = cj.solve(robot, jnp.asarray(inputs["alpha_rad"]), jnp.asarray(inputs["beta_m"]))
    assert bool(sol.converged)
    tip = np.asarray(sol.tip_position)
    torque = np.asarray(sol.base_torque)
    errors = [
        (
            np.max(np.abs(tip - np.asarray(ref["tip_position_m"]))),
            np.max(np.abs(torque - np.asarray(ref["base_torques_Nm"]))),
            ref,
        )
        for ref in case["solutions"]
    ]
    tip_error, torque_error, ref = min(errors, key=lambda e: e[0])
    assert tip_error < 1e-6, f"tip {tip} is {tip_error:.3g} m from every listed equilibrium"
    assert torque_error < 1e-5
    # the other outputs of the matched equilibrium
    np.testing.assert_allclose(sol.tip_rotation, ref["tip_rotation_matrix"], atol=1e-5)
    np.testing.assert_allclose(sol.energy, ref["elastic_energy_J"], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(sol.base_twist, ref["psi_at_s0_rad"], atol=1e-5)
    # The default branch choice returns a stable equilibrium, and the reference agrees.
    assert bool(sol.stable) and ref["stable"]


def test_published_cpp_test_robot(test_robot):
    # A published C++ implementation's 3-tube test robot at alpha = 0.
    sol = cj.solve(test_robot, jnp.zeros(3), cj.examples.TEST_ROBOT_TRANSLATION)
    np.testing.assert_allclose(sol.tip_position * 1e3, [0.0, -55.709, 103.004], atol=1e-3)


def test_default_accuracy_against_tight_reference(test_robot):
    # The README's promise: the default integrator is within 1 micrometre of a tight
    # adaptive reference on 100-250 mm robots.
    rotation = jnp.array([0.9, -2.2, 1.4])
    translation = jnp.array([-0.15, -0.12, -0.07])
    default = cj.solve(test_robot, rotation, translation)
    tight = cj.solve(test_robot, rotation, translation, integrator=cj.Adaptive())
    assert float(jnp.max(jnp.abs(default.tip_position - tight.tip_position))) < 1e-6


def _hard_robots():
    helix = idealised_robot(
        [
            tube(2e-3, 1e-3, 50e9, 0.3, 0.1, cj.Helix(30.0, 10.0)),
            tube(2e-3, 1e-3, 50e9, 0.3, 0.1, cj.Helix(30.0, -10.0)),
        ]
    )
    mixed = cj.Robot(
        [
            tube(0.9e-3, 0.7e-3, 60e9, 0.33, 0.2, cj.Arc(40.0, start=0.1)),
            tube(1.3e-3, 1.1e-3, 60e9, 0.33, 0.15, cj.Helix(25.0, 15.0, start=0.08)),
            tube(1.7e-3, 1.5e-3, 60e9, 0.33, 0.1, cj.Arc(20.0, start=0.05)),
        ]
    )
    return {
        # Strongly curved helices of opposite hands, 100 mm (the case where a static
        # step count left 1.85 micrometres).
        "helix": (helix, [0.0, np.pi], [0.0, 0.0]),
        "strong_mixed": (mixed, [0.2, 1.7, -2.5], [-0.06, -0.04, -0.02]),
    }


@pytest.mark.parametrize(
    "name",
    # strong_mixed: ~25 s more of compilation for a second hard robot; run with -m slow.
    ["helix", pytest.param("strong_mixed", marks=pytest.mark.slow)],
)
def test_hard_robots_within_a_micrometre_and_the_error_estimate_tracks_it(name):
    robot, rotation, translation = _hard_robots()[name]
    rotation, translation = jnp.asarray(rotation), jnp.asarray(translation)
    default = cj.solve(robot, rotation, translation)
    tight = cj.solve(
        robot,
        rotation,
        translation,
        initial_guess=default,
        integrator=cj.Adaptive(),
        branch="nearest",
    )
    error = float(jnp.max(jnp.abs(default.tip_position - tight.tip_position)))
    assert error < 1e-6
    # Step doubling at the root: a slight overestimate of the true error, of its size.
    estimate = float(default.error_estimate)
    assert error <= estimate <= 3 * error + 1e-12
