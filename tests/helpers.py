"""Shared test helpers: robot builders, the reference cases, comparisons."""

import json
import pathlib
import warnings

import jax.numpy as jnp
import numpy as np

import cannula_jax as cj

DATA = pathlib.Path(__file__).parent / "data"


def tube(od=2e-3, id_=1e-3, E=50e9, nu=0.3, length=0.1, precurvature=None, G=None):
    kwargs = dict(shear_modulus=G) if G is not None else dict(poisson_ratio=nu)
    return cj.Tube(
        outer_diameter=od,
        inner_diameter=id_,
        youngs_modulus=E,
        length=length,
        precurvature=cj.Straight() if precurvature is None else precurvature,
        **kwargs,
    )


def idealised_robot(tubes):
    """A robot of tubes that could not physically nest (the paper's idealisation)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cj.NestingWarning)
        return cj.Robot(tubes)


def reference_cases():
    with open(DATA / "reference_cases.json") as f:
        return json.load(f)["cases"]


def reference_robot(case):
    tubes = []
    for t in case["inputs"]["tubes"]:
        tubes.append(
            tube(
                od=t["od_m"],
                id_=t["id_m"],
                E=t["E_Pa"],
                G=t["G_Pa"],
                length=t["straight_length_m"] + t["curved_length_m"],
                precurvature=cj.Helix(
                    t["kappa_per_m"], t["tau_per_m"], start=t["straight_length_m"]
                ),
            )
        )
    return idealised_robot(tubes)


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def assert_close(name, actual, expected, atol, rtol=0.0):
    actual = np.asarray(actual)
    expected = np.asarray(expected)
    np.testing.assert_allclose(
        actual, expected, atol=atol, rtol=rtol, err_msg=f"field `{name}` differs"
    )


def as_array(x):
    return jnp.asarray(x, dtype=jnp.float64)
