"""Shared test helpers: robot builders, the reference cases, comparisons."""

import json
import pathlib
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.special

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


# --- External loads ----------------------------------------------------------------------

#: Nitinol, kg/m^3.
NITINOL_DENSITY = 6450.0


def with_density(robot, density=NITINOL_DENSITY):
    """The same tubes with a density (kg/m^3, one for all or one per tube), so that gravity
    can load them. The robot's structure is that of any other robot built this way."""
    densities = np.broadcast_to(np.asarray(density, float), (robot.num_tubes,))
    tubes = []
    for t, rho in zip(robot.tubes, densities):
        elastic = (
            dict(poisson_ratio=t.poisson_ratio)
            if t.poisson_ratio is not None
            else dict(shear_modulus=t.shear_modulus_)
        )
        tubes.append(
            cj.Tube(
                outer_diameter=t.outer_diameter,
                inner_diameter=t.inner_diameter,
                youngs_modulus=t.youngs_modulus,
                length=t.length,
                precurvature=t.precurvature,
                density=float(rho),
                **elastic,
            )
        )
    return idealised_robot(tubes)


def loaded_test_robot():
    """`cj.examples.three_tube_test_robot()` with nitinol's density: the structure that the
    load tests share (one compilation), built from Arc precurvatures and Poisson ratios."""
    return with_density(cj.examples.three_tube_test_robot())


def loaded_reference_robot(case):
    """A reference case's robot with the structure of `loaded_test_robot` (Arc precurvatures
    for untwisted tubes, nu = E / (2 G) - 1, a density on every tube: the case's, else
    nitinol's, which is harmless where the case has no gravity)."""
    tubes = []
    for t in case["inputs"]["tubes"]:
        assert t["tau_per_m"] == 0.0, "loaded reference cases are circular"
        tubes.append(
            cj.Tube(
                outer_diameter=t["od_m"],
                inner_diameter=t["id_m"],
                youngs_modulus=t["E_Pa"],
                poisson_ratio=t["E_Pa"] / (2 * t["G_Pa"]) - 1,
                length=t["straight_length_m"] + t["curved_length_m"],
                precurvature=cj.Arc(curvature=t["kappa_per_m"], start=t["straight_length_m"]),
                density=t.get("density_kg_m3", NITINOL_DENSITY),
            )
        )
    return idealised_robot(tubes)


def straight_bundle(span=0.1):
    """The test robot's three tubes made straight, with nitinol's density, translated so that
    all three tips are flush at `s = span`: one straight cantilever of stiffness
    sum(E_i I_i) and weight sum(rho_i A_i) per metre, with the structure of
    `loaded_test_robot` (zero-curvature arcs, whose breakpoints cut the span in quarters).
    Returns (robot, translation)."""
    tubes, translation = [], []
    for k, t in enumerate(cj.examples.three_tube_test_robot().tubes):
        length = float(t.length)
        beta = span - length
        breakpoint = (k + 1) * span / 4  # in s; the tube's own arc length is s - beta
        tubes.append(
            cj.Tube(
                outer_diameter=t.outer_diameter,
                inner_diameter=t.inner_diameter,
                youngs_modulus=t.youngs_modulus,
                poisson_ratio=t.poisson_ratio,
                length=length,
                precurvature=cj.Arc(curvature=0.0, start=breakpoint - beta),
                density=NITINOL_DENSITY,
            )
        )
        translation.append(beta)
    return idealised_robot(tubes), jnp.asarray(translation)


def rotation_vector(R):
    """The rotation vector (axis times angle, rad) of a rotation matrix (angle < pi)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R)).as_rotvec()


def elliptic_elastica(EI, L, F):
    """Tip (dx, dz) of a cantilever under a perpendicular dead tip force F, in closed form.

    With $1 + \\sin\\theta = 2p^2\\sin^2\\phi$ the first integral of the elastica gives
    $L\\sqrt{F/EI} = K(p) - F(\\phi_1, p)$, $\\sin\\phi_1 = 1/(p\\sqrt2)$, and
    $x = L - 2\\sqrt{EI/F}\\,(E(p) - E(\\phi_1, p))$, $z = \\sqrt{EI/F}\\sqrt{2(2p^2 - 1)}$
    (Bisshopp & Drucker 1945). SciPy's elliptic integrals take the parameter $m = p^2$.
    """
    phi1 = lambda m: np.arcsin(1 / np.sqrt(2 * m))
    span = lambda m: scipy.special.ellipk(m) - scipy.special.ellipkinc(phi1(m), m)
    m = scipy.optimize.brentq(
        lambda m: span(m) - L * np.sqrt(F / EI), 0.5 + 1e-15, 1 - 1e-15, xtol=1e-15, rtol=1e-15
    )
    x = L - 2 * np.sqrt(EI / F) * (scipy.special.ellipe(m) - scipy.special.ellipeinc(phi1(m), m))
    z = np.sqrt(EI / F) * np.sqrt(2 * (2 * m - 1))
    return np.array([x, z - L])


#: The name the calibration tests use for `rotation_from_vector`.
rotation_matrix = rotation_from_vector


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
    **loads,
):
    """Tracked points of `robot` at the actuations, as a tracker would measure them: the
    tip (plus `tip_offset` in the tip frame) mapped by the registration (`rotation`,
    `translation`) and perturbed by Gaussian noise of `noise` m per coordinate.

    Along a path (`cj.sweep`, warm-started, snaps included) or each actuation on its own
    (`cj.solve`, default branch), under the `loads` (`tip_force=`, ... as `cj.solve`).
    Returns (measured (m, 3), tip frames (m, 3, 3) in the
    tracker frame, the noise added (m, 3))."""
    import jax

    rotations = np.asarray(rotations, dtype=float)
    translations = np.broadcast_to(np.asarray(translations, dtype=float), rotations.shape)
    if path:
        solution = cj.sweep(robot, rotations, translations, **loads).solution
    else:
        solution = jax.jit(jax.vmap(lambda a, b: cj.solve(robot, a, b, throw=False, **loads)))(
            rotations, translations
        )
    assert bool(np.all(np.asarray(solution.converged))), "synthetic data: a solve failed"
    tip = np.asarray(solution.tip_position)
    frame = np.asarray(solution.tip_rotation)
    point = tip + frame @ np.asarray(tip_offset, dtype=float)
    added = noise * np.random.default_rng(seed).standard_normal(point.shape)
    measured = point @ np.asarray(rotation).T + np.asarray(translation) + added
    return measured, np.asarray(rotation) @ frame, added


#: Measurement noise of the synthetic calibration data, m per coordinate.
CALIBRATION_NOISE = 1e-4


def scaled_curvatures(robot, factors):
    return eqx.tree_at(
        lambda r: [t.precurvature.curvatures for t in r.tubes],
        robot,
        [t.precurvature.curvatures * f for t, f in zip(robot.tubes, factors)],
    )


def assert_recovered(cal, truth: dict, sigmas=3.0):
    """Every identifiable parameter named in `truth` within `sigmas` standard errors."""
    for name, value in truth.items():
        k = cal.names.index(name)
        assert cal.identifiable[k], f"{name} not identifiable"
        error = abs(cal.values[k] - value) / cal.standard_errors[k]
        assert error < sigmas, (
            f"{name}: fitted {cal.values[k]:.6g} +- {cal.standard_errors[k]:.2g}, true "
            f"{value:.6g} ({error:.1f} standard errors)"
        )


def first_starts(robot, rotations, translations):
    """Each configuration's first start: the rigid guess, after the coarse polish, after the
    polish with its fine chord step; and the configuration's coupling angle."""
    from cannula_jax._guess import coarse_polish, coupling_angle, start_table
    from cannula_jax._integrator import FixedSteps, static_substeps
    from cannula_jax._solve import PRIMARY_STARTS, prepare

    integrator = FixedSteps()
    substeps = static_substeps(integrator, robot)

    @jax.jit
    @jax.vmap
    def first_start(rotation, translation):
        _, _, rotation, field, secs = prepare(robot, rotation, translation, None)
        table, _ = start_table(field, rotation, secs, integrator, substeps, PRIMARY_STARTS)
        coarse = coarse_polish(field, rotation, secs, table[0], integrator)
        fine = coarse_polish(field, rotation, secs, table[0], integrator, fine=substeps)
        return table[0], coarse, fine, coupling_angle(secs)

    starts = first_start(jnp.asarray(rotations), jnp.asarray(translations))
    return [np.asarray(v) for v in starts]
