"""Calibration: identifiability, a user's function from a vector to a robot, and the
exact Jacobian of the residuals against central differences (split from `test_calibrate`
so that the two files' compilations run in parallel processes).
"""

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    CALIBRATION_NOISE as NOISE,
    assert_recovered,
    rotation_matrix,
    synthetic_measurements,
    tube,
    two_tube_near_threshold,
    with_density,
)

import cannula_jax as cj
from cannula_jax import _calibrate

# --------------------------------------------------------------------------------------
# Identifiability, a user's function, the Jacobian


@pytest.fixture(scope="module")
def small_path():
    """A short path of the multistable robot (no snap), measured without registration."""
    robot, translation, _ = two_tube_near_threshold(1.3, transmission=0.05)
    angle = np.linspace(0.0, 0.8 * np.pi, 16)
    rotations = np.stack([0.3 * angle, angle], 1)
    measured, _, _ = synthetic_measurements(robot, rotations, translation, noise=NOISE, seed=4)
    return robot, rotations, translation, measured


def test_youngs_modulus_alone_is_not_identifiable_from_positions(small_path):
    robot, rotations, translation, measured = small_path
    start = eqx.tree_at(
        lambda r: [t.youngs_modulus for t in r.tubes], robot, [jnp.asarray(60e9)] * 2
    )
    with pytest.warns(cj.IdentifiabilityWarning, match="youngs_modulus:shared.*ratios"):
        cal = cj.calibrate(
            start,
            rotations,
            translation,
            measured,
            fit=["youngs_modulus:shared"],
            registration=False,
        )
    assert cal.names == ("youngs_modulus:shared",)
    assert not cal.identifiable[0]
    assert np.isnan(cal.values[0]) and np.isnan(cal.standard_errors[0])
    assert "not identifiable" in cal.summary()
    # Left at its initial value, and the shape (hence the fit) does not depend on it.
    assert float(cal.robot.tubes[0].youngs_modulus) == 60e9
    assert cal.rms_error == pytest.approx(np.sqrt(3) * NOISE, rel=0.35)


def fit_under_load(start, small_path, measured, fit, **options):
    """`cj.calibrate` of the small path without registration, where a warning that the
    fitted parameters are not identifiable is an error (the load makes them so)."""
    _, rotations, translation, _ = small_path
    with warnings.catch_warnings():
        warnings.simplefilter("error", cj.IdentifiabilityWarning)
        return cj.calibrate(
            start, rotations, translation, measured, fit=fit, registration=False, **options
        )


@pytest.mark.slow  # ~100 s: compiles the loaded solve, its sweep and its Jacobian
def test_a_known_tip_force_makes_the_common_modulus_identifiable(small_path):
    # With a known load the deflection measures the stiffness itself, not only ratios: the
    # same path as above, pushed sideways by 0.5 N, recovers a common Young's modulus that
    # starts 25 % off.
    robot, rotations, translation, _ = small_path
    force = np.array([0.5, 0.0, 0.0])
    measured, _, _ = synthetic_measurements(
        robot, rotations, translation, noise=NOISE, seed=5, tip_force=force
    )
    truth = float(robot.tubes[0].youngs_modulus)
    start = eqx.tree_at(
        lambda r: [t.youngs_modulus for t in r.tubes], robot, [jnp.asarray(1.25 * truth)] * 2
    )
    cal = fit_under_load(start, small_path, measured, ["youngs_modulus:shared"], tip_force=force)
    assert_recovered(cal, {"youngs_modulus:shared": truth})
    assert cal.rms_error == pytest.approx(np.sqrt(3) * NOISE, rel=0.35)


@pytest.mark.slow  # ~100 s: compiles the solve under gravity, its sweep and its Jacobian
def test_a_tip_mass_under_gravity_is_recovered(small_path):
    # The same path with the tubes' own weight and a 50 g tool at the tip, gravity across
    # the robot: the tool's mass, started 30 % low, is recovered (density known).
    robot, rotations, translation, _ = small_path
    robot = with_density(robot)
    gravity, mass = np.array([9.81, 0.0, 0.0]), 0.05
    measured, _, _ = synthetic_measurements(
        robot,
        rotations,
        translation,
        noise=NOISE,
        seed=6,
        tip_force=mass * gravity,
        gravity=gravity,
    )
    cal = fit_under_load(
        robot, small_path, measured, ["tip_mass"], tip_mass=0.7 * mass, gravity=gravity
    )
    assert_recovered(cal, {"tip_mass": mass})
    assert cal.rms_error == pytest.approx(np.sqrt(3) * NOISE, rel=0.35)


def test_a_function_from_a_vector_to_a_robot(small_path):
    robot, rotations, translation, measured = small_path
    kappa = float(robot.tubes[0].precurvature.curvature)

    def build(p):
        # p = (curvature of tube 1 in 1/m, curvature of tube 2 relative to tube 1)
        return eqx.tree_at(
            lambda r: [r.tubes[0].precurvature.curvatures, r.tubes[1].precurvature.curvatures],
            robot,
            [p[0][None], (p[0] * p[1])[None]],
        )

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = cj.calibrate(
            None,
            rotations,
            translation,
            measured,
            fit=build,
            initial_parameters=[1.15 * kappa, 0.9],
            parameter_names=["kappa_1", "ratio"],
            registration=False,
        )
    assert cal.names == ("kappa_1", "ratio")
    assert_recovered(cal, {"kappa_1": kappa, "ratio": 1.0})


@pytest.fixture(scope="module")
def jacobian_problem():
    # Staggered tubes of different stiffness, so that every parameter acts.
    robot = cj.Robot(
        [
            tube(
                od=1.0e-3,
                id_=0.7e-3,
                E=60e9,
                nu=0.33,
                length=0.22,
                precurvature=cj.Arc(14.0, start=0.15),
            ),
            tube(
                od=1.6e-3,
                id_=1.2e-3,
                E=55e9,
                nu=0.3,
                length=0.15,
                precurvature=cj.Arc(9.0, start=0.1),
            ),
        ]
    )
    rotations = np.array([[0.1, 0.5], [0.4, -0.2], [-0.3, 1.0], [0.8, 0.3], [0.0, -1.1]])
    translations = np.array(
        [[-0.08, -0.06], [-0.07, -0.05], [-0.09, -0.06], [-0.06, -0.04], [-0.08, -0.05]]
    )
    measured, frames, _ = synthetic_measurements(
        robot,
        rotations,
        translations,
        noise=5e-4,
        seed=5,
        path=False,
        rotation=rotation_matrix([0.1, 0.2, -0.3]),
        translation=np.array([0.01, 0.0, 0.1]),
    )
    setup = _calibrate._setup(
        robot,
        rotations,
        translations,
        measured,
        fit=[
            "curvature",
            "straight_length",
            "youngs_modulus:2",
            "poisson_ratio:1",
            "rotation_offset:2",
            "translation_offset:1",
            "tip_offset",
        ],
        registration=True,
        measured_tip_rotations=frames,
        orientation_weight=0.02,
        weights=np.array([1.0, 2.0, 0.5, 1.0, 1.5]),
        path=False,
        initial_parameters=None,
        parameter_names=None,
        tip_mass=None,
        max_iterations=1,
        tolerance=1e-6,
        say=lambda *_: None,
        started=0.0,
        solve_options={},
    )
    return setup


def test_jacobian_of_the_residuals_against_central_differences(jacobian_problem):
    setup = jacobian_problem
    problem = setup.problem
    warm = _calibrate._take(setup.held, setup.rows)
    # Away from z = 0, so that every map's derivative is exercised off its centre.
    z = setup.z0 + 0.02 * jnp.arange(1, setup.z0.size + 1) / setup.z0.size
    r, J, _ = eqx.filter_jit(_calibrate._evaluate)(problem, z, warm, jnp.inf)
    assert np.all(np.isfinite(np.asarray(J)))
    residuals = eqx.filter_jit(lambda z: problem.residuals(z, warm)[0])
    h = 1e-5
    columns = []
    for k in range(z.size):
        e = jnp.zeros_like(z).at[k].set(h)
        columns.append((residuals(z + e) - residuals(z - e)) / (2 * h))
    fd = np.stack([np.asarray(c) for c in columns], 1)
    scale = np.abs(fd).max(axis=0) + 1e-3
    error = np.abs(np.asarray(J) - fd).max(axis=0) / scale
    assert np.all(error < 1e-5), dict(zip(problem.pmap.names, error))
