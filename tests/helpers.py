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


def rotation_matrix(vector):
    """exp of the skew matrix of `vector` (Rodrigues), NumPy: an independent rotation for
    synthetic registrations."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(vector, dtype=float)).as_matrix()


def synthetic_measurements(
    robot,
    rotations,
    translations,
    *,
    rotation=np.eye(3),
    translation=np.zeros(3),
    tip_offset=np.zeros(3),
    noise=1e-4,
    seed=0,
    path=True,
):
    """Tracked points of `robot` at the actuations, as a tracker would measure them: the
    tip (plus `tip_offset` in the tip frame) mapped by the registration (`rotation`,
    `translation`) and perturbed by Gaussian noise of `noise` m per coordinate.

    Along a path (`cj.sweep`, warm-started, snaps included) or each actuation on its own
    (`cj.solve`, default branch). Returns (measured (m, 3), tip frames (m, 3, 3) in the
    tracker frame, the noise added (m, 3))."""
    import jax

    rotations = np.asarray(rotations, dtype=float)
    translations = np.broadcast_to(np.asarray(translations, dtype=float), rotations.shape)
    if path:
        solution = cj.sweep(robot, rotations, translations).solution
    else:
        solution = jax.jit(jax.vmap(lambda a, b: cj.solve(robot, a, b, throw=False)))(
            rotations, translations
        )
    assert bool(np.all(np.asarray(solution.converged))), "synthetic data: a solve failed"
    tip = np.asarray(solution.tip_position)
    frame = np.asarray(solution.tip_rotation)
    point = tip + frame @ np.asarray(tip_offset, dtype=float)
    added = noise * np.random.default_rng(seed).standard_normal(point.shape)
    measured = point @ np.asarray(rotation).T + np.asarray(translation) + added
    return measured, np.asarray(rotation) @ frame, added
