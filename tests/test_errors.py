"""Bad input gets a named error; failed solves say so."""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tube

import cannula_jax as cj


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(od=1e-3, id_=1e-3), "inner_diameter"),
        (dict(od=1e-3, id_=1.2e-3), "inner_diameter"),
        (dict(length=0.0), "length"),
        (dict(length=-0.1), "length"),
        (dict(od=-1e-3, id_=0.0), "outer_diameter"),
        (dict(E=0.0), "youngs_modulus"),
        (dict(E=float("nan")), "youngs_modulus"),
        (dict(nu=0.7), "poisson_ratio"),
        (dict(length=0.1, precurvature=cj.Arc(10.0, start=0.2)), "beyond the tube's end"),
        (dict(precurvature=cj.Arc(float("nan"))), "curvatures"),
    ],
)
def test_invalid_tubes_are_rejected_with_the_field_named(kwargs, field):
    with pytest.raises(ValueError, match=field):
        tube(**kwargs)


def test_exactly_one_of_poisson_ratio_and_shear_modulus():
    with pytest.raises(ValueError, match="exactly one"):
        cj.Tube(1e-3, 0.5e-3, 50e9, 0.1)
    with pytest.raises(ValueError, match="exactly one"):
        cj.Tube(1e-3, 0.5e-3, 50e9, 0.1, poisson_ratio=0.3, shear_modulus=20e9)


def test_tubes_that_cannot_nest_warn():
    with pytest.warns(cj.NestingWarning, match="tube 1"):
        cj.Robot([tube(od=1.2e-3, id_=1.0e-3), tube(od=1.5e-3, id_=1.1e-3)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cj.Robot([tube(od=1.0e-3, id_=0.8e-3), tube(od=1.5e-3, id_=1.1e-3)])


def test_empty_robot_is_rejected():
    with pytest.raises(ValueError, match="at least one tube"):
        cj.Robot([])


@pytest.mark.parametrize(
    "translation, message",
    [
        ([-0.12, -0.10, 0.01], "tube 3"),
        ([-0.09, -0.10, -0.08], "tube 1"),
        ([-0.12, -0.05, -0.08], "tube 2"),
        ([-0.30, -0.28, -0.27], "behind the constraint point"),
        ([-0.20, -0.01, -0.005], "tip of tube 1"),
    ],
)
def test_invalid_actuation_names_the_tubes(test_robot, translation, message):
    with pytest.raises(ValueError, match=message):
        cj.solve(test_robot, jnp.zeros(3), jnp.asarray(translation))


def test_wrong_shapes_are_rejected(test_robot):
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        cj.solve(test_robot, jnp.zeros(2))
    with pytest.raises(ValueError, match="translation"):
        cj.solve(test_robot, jnp.zeros(3), jnp.zeros(4))


def test_non_convergence_raises_or_is_flagged(paper_robot):
    rotation = jnp.asarray(cj.examples.PAPER_FIG3_ROTATION)
    with pytest.raises(cj.ConvergenceError, match="no equilibrium"):
        cj.solve(paper_robot, rotation, max_steps=1)
    sol = cj.solve(paper_robot, rotation, max_steps=1, throw=False)
    assert not bool(sol.converged)
    assert sol.result == cj.RESULTS.nonlinear_max_steps_reached
    assert np.all(np.isnan(np.asarray(sol.position)))
    assert np.all(np.isnan(np.asarray(sol.base_torque)))


@pytest.mark.parametrize("kwargs, field", [({"steps": 0}, "steps"), ({"refine": 0}, "refine")])
def test_fixed_steps_counts_must_be_positive(kwargs, field):
    with pytest.raises(ValueError, match=f"`{field}` must be >= 1"):
        cj.FixedSteps(**kwargs)
