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


def two_tube_near_threshold(fraction, transmission=0.0, unequal=False, length=0.1, nu=0.3):
    """Two fully overlapping circular tubes whose lambda is `fraction` of the snapping
    threshold, found from the closed form (Gilbert et al. 2016):
    lambda L^2 = (pi/2)^2 without transmissions, sqrt(lambda) L_t tan(sqrt(lambda) L) = 1
    with straight transmissions of length L_t. Returns (robot, translation, lambda)."""
    from scipy.optimize import brentq

    geometry = [(1.6e-3, 1.2e-3), (2.2e-3, 1.8e-3)] if unequal else [(2e-3, 1e-3)] * 2
    ratio = 0.5 if unequal else 1.0  # kappa_2 / kappa_1
    E = 50e9
    EI = [E * np.pi * (od**4 - id_**4) / 64 for od, id_ in geometry]
    GJ = [E / (2 * (1 + nu)) * np.pi * (od**4 - id_**4) / 32 for od, id_ in geometry]
    # lambda = c kappa_1^2
    c = EI[0] * EI[1] * ratio / (EI[0] + EI[1]) * (1 / GJ[0] + 1 / GJ[1])
    if transmission == 0.0:
        lam_threshold = (np.pi / 2 / length) ** 2
    else:
        root = brentq(
            lambda r: r * transmission * np.tan(r * length) - 1, 1e-9, np.pi / 2 / length - 1e-12
        )
        lam_threshold = root**2
    kappa = np.sqrt(fraction * lam_threshold / c)
    tubes = [
        tube(
            od=od,
            id_=id_,
            E=E,
            nu=nu,
            length=transmission + length,
            precurvature=cj.Arc(curvature=k, start=transmission),
        )
        for (od, id_), k in zip(geometry, (kappa, ratio * kappa))
    ]
    translation = jnp.full((2,), -transmission)
    return idealised_robot(tubes), translation, fraction * lam_threshold


def rotation_from_vector(v):
    """exp(hat(v)) by Rodrigues' formula (NumPy): the rotation by |v| rad about v."""
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if angle < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(angle) / angle * K + (1 - np.cos(angle)) / angle**2 * (K @ K)


def gaussian_spread_statistics(errors, covariance):
    """How well `errors` (N, k) look like N draws from N(0, covariance).

    Returns `(mean_statistic, covariance_statistic, whitened_covariance)`: with the errors
    whitened by the covariance's Cholesky factor (e_j ~ N(0, I) if the covariance is
    right), `N |mean(e)|^2 ~ chi2(k)`, and the likelihood-ratio statistic for
    `Cov(e) = I`, `N (tr S - log det S - k) ~ chi2(k (k + 1) / 2)` (S the sample
    covariance about the sample mean); both compared with `scipy.stats.chi2.ppf`.
    """
    errors = np.asarray(errors, dtype=float)
    N, k = errors.shape
    L = np.linalg.cholesky(np.asarray(covariance, dtype=float))
    e = np.linalg.solve(L, errors.T).T
    mean = e.mean(axis=0)
    S = np.cov(e.T, bias=True)
    mean_statistic = N * float(mean @ mean)
    covariance_statistic = N * float(np.trace(S) - np.linalg.slogdet(S)[1] - k)
    return mean_statistic, covariance_statistic, S
