"""Elastic stability, multiple equilibria and snapping, against closed forms and the
independent reference cases."""

from contextlib import nullcontext

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import reference_cases, reference_robot, two_tube_near_threshold

import cannula_jax as cj

PI_APART = jnp.array([0.0, jnp.pi])
VARIANTS = [(False, 0.0), (False, 0.05), (True, 0.0), (True, 0.05)]
VARIANT_IDS = ["equal", "equal-transmission", "unequal", "unequal-transmission"]


def closed_form_margin(lam, length, transmission):
    # The Jacobi field of the planar solution at a relative rotation of pi:
    # eta'' = -lambda eta, eta(0) = L_t eta'(0), eta'(0) = 1 -> eta'(L).
    root = np.sqrt(lam)
    return np.cos(root * length) - root * transmission * np.sin(root * length)


@pytest.mark.parametrize("unequal, transmission", VARIANTS, ids=VARIANT_IDS)
def test_two_tube_threshold_one_solution_below_three_above(unequal, transmission):
    below, b_below, _ = two_tube_near_threshold(0.98, transmission, unequal)
    above, b_above, _ = two_tube_near_threshold(1.02, transmission, unequal)

    one = cj.equilibria(below, PI_APART, b_below)
    assert one.energy.shape == (1,)
    assert bool(one.stable[0])

    three = cj.equilibria(above, PI_APART, b_above)
    assert three.energy.shape == (3,)
    # A mirror pair of stable equilibria below the unstable planar one.
    np.testing.assert_array_equal(np.asarray(three.stable), [True, True, False])
    np.testing.assert_allclose(three.energy[0], three.energy[1], rtol=1e-9)
    assert float(three.energy[2]) > float(three.energy[0])
    np.testing.assert_allclose(three.tip_position[0, 0], -three.tip_position[1, 0], rtol=1e-6)
    np.testing.assert_allclose(three.base_torque[2], 0.0, atol=1e-12)


@pytest.mark.parametrize("unequal, transmission", VARIANTS, ids=VARIANT_IDS)
@pytest.mark.parametrize("fraction", [0.5, 0.98, 1.02, 1.5])
def test_margin_of_planar_solution_is_the_closed_form(unequal, transmission, fraction):
    robot, translation, lam = two_tube_near_threshold(fraction, transmission, unequal)
    # The planar equilibrium at a relative rotation of pi has zero torques; Newton from
    # there with `nearest` keeps it even when it is unstable.
    with pytest.warns(cj.UnstableEquilibriumWarning) if fraction > 1 else nullcontext():
        sol = cj.solve(robot, PI_APART, translation, initial_guess=jnp.zeros(2), branch="nearest")
    np.testing.assert_allclose(sol.base_torque, 0.0, atol=1e-12)
    expected = closed_form_margin(lam, 0.1, transmission)
    # Within the default integrator's accuracy (the margin is a determinant of order 1).
    np.testing.assert_allclose(sol.stability_margin, expected, rtol=1e-5, atol=1e-6)
    assert bool(sol.stable) == (fraction < 1)
    # The closed-form design test agrees in sign and value.
    np.testing.assert_allclose(cj.two_tube_snap_free(robot, translation), expected, rtol=1e-9)


def test_margin_gradient_matches_closed_form():
    # d/dkappa of cos(sqrt((1 + nu)) kappa L) for two equal tubes, no transmissions.
    robot, translation, lam = two_tube_near_threshold(0.7)
    kappa = float(robot.tubes[0].precurvature.curvatures[0])

    def margin(k):
        tubes = [
            cj.Tube(
                outer_diameter=t.outer_diameter,
                inner_diameter=t.inner_diameter,
                youngs_modulus=t.youngs_modulus,
                poisson_ratio=0.3,
                length=t.length,
                precurvature=cj.Arc(curvature=k),
            )
            for t in robot.tubes
        ]
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cj.NestingWarning)
            r = cj.Robot(tubes)
        return cj.solve(
            r, PI_APART, translation, initial_guess=jnp.zeros(2), branch="nearest"
        ).stability_margin

    # Forward mode (one tangent) compiles faster than reverse here; both go through the
    # implicit adjoint of the root find. Jitted whole: 24 s to trace and compile, where
    # the eager jacfwd (the jvp of solve's own jit, compiled alone) took 33 s.
    grad = jax.jit(jax.jacfwd(margin))(jnp.asarray(kappa))
    root = np.sqrt(1.3)
    np.testing.assert_allclose(grad, -np.sin(root * kappa * 0.1) * root * 0.1, rtol=1e-6)


@pytest.mark.slow  # ~55 s; the multistart is checked against the branch policy in test_branch
def test_reference_case_with_three_equilibria():
    (case,) = [c for c in reference_cases() if c["name"].startswith("c07")]
    robot = reference_robot(case)
    alpha, beta = jnp.asarray(case["inputs"]["alpha_rad"]), jnp.asarray(case["inputs"]["beta_m"])
    found = cj.equilibria(robot, alpha, beta)
    refs = case["solutions"]  # sorted by energy, like ours
    assert found.energy.shape == (len(refs),) == (3,)
    matched = []
    for ref in refs:
        distance = np.max(np.abs(np.asarray(found.tip_position) - ref["tip_position_m"]), axis=1)
        matched.append(int(np.argmin(distance)))
        assert distance.min() < 1e-6
    assert sorted(matched) == [0, 1, 2]
    np.testing.assert_allclose(
        found.energy, [r["elastic_energy_J"] for r in refs], rtol=1e-5, atol=1e-9
    )
    np.testing.assert_array_equal(np.asarray(found.stable)[matched], [r["stable"] for r in refs])

    # solve returns a stable one by default, and says so when asked for the nearest.
    default = cj.solve(robot, alpha, beta)
    assert bool(default.stable)
    tip = np.asarray(default.tip_position)
    assert min(np.max(np.abs(tip - r["tip_position_m"])) for r in refs[:2]) < 1e-6
    # Newton from (near) the unstable one stays there with `nearest`, and warns.
    unstable = jax.tree.map(lambda x: x[matched[2]], found)
    with pytest.warns(cj.UnstableEquilibriumWarning):
        nearest = cj.solve(
            robot, alpha, beta, initial_guess=1.001 * unstable.base_twist_rate, branch="nearest"
        )
    np.testing.assert_allclose(nearest.tip_position, refs[2]["tip_position_m"], atol=1e-6)


UNIQUE = [
    # c10 (three tubes): ~30 s more of compilation, run with -m slow.
    pytest.param(c, id=c["name"], marks=[pytest.mark.slow] if c["name"][:3] == "c10" else [])
    for c in reference_cases()
    if c["name"][:3] in ("c01", "c10")
]


@pytest.mark.parametrize("case", UNIQUE)
def test_unique_cases_have_exactly_one_stable_equilibrium(case):
    robot = reference_robot(case)
    found = cj.equilibria(
        robot, jnp.asarray(case["inputs"]["alpha_rad"]), jnp.asarray(case["inputs"]["beta_m"])
    )
    assert found.energy.shape == (1,)
    assert bool(found.stable[0])
    np.testing.assert_allclose(
        found.tip_position[0], case["solutions"][0]["tip_position_m"], atol=1e-6
    )


@pytest.fixture(scope="module")
def full_turn():
    angle = np.linspace(0.0, 2 * np.pi, 121)
    return np.stack([np.zeros_like(angle), angle], axis=1)


def test_sweep_above_threshold_folds_and_snaps_once(full_turn):
    from scipy.integrate import solve_ivp
    from scipy.optimize import minimize_scalar

    robot, translation, lam = two_tube_near_threshold(1.3)
    result = cj.sweep(robot, full_turn, translation)
    assert bool(np.all(result.converged)) and bool(np.all(result.stable))
    (snap,) = result.snap_indices
    # Rotating forward, the followed branch survives past pi (hysteresis) and the
    # relative tip angle jumps across pi.
    assert full_turn[snap - 1, 1] > np.pi
    relative = np.asarray(result.tip_twist[:, 1] - result.tip_twist[:, 0])
    assert relative[snap - 1] < np.pi < relative[snap]
    # The followed branch was about to fold: its margin had dropped well below the
    # margin at the start of the path.
    assert float(result.stability_margin[snap - 1]) < 0.5 * float(result.stability_margin[0])

    # Independently (SciPy): equal tubes obey theta'' = lambda sin(theta) for theta = psi_2 -
    # psi_1, with theta'(L) = 0. Integrating back from each tip angle must give the base angle,
    # and the fold is the largest base angle on the lower branch.
    def base_angle(tip_angle):
        ode = lambda s, y: [y[1], lam * np.sin(y[0])]
        back = solve_ivp(ode, (0.1, 0.0), [tip_angle, 0.0], rtol=1e-11, atol=1e-12)
        return back.y[0, -1]

    base = np.asarray([base_angle(t) for t in relative])
    np.testing.assert_allclose(base, full_turn[:, 1], atol=1e-6)
    fold = -minimize_scalar(
        lambda t: -base_angle(t), bounds=(np.pi / 4, np.pi), method="bounded"
    ).fun
    assert full_turn[snap - 1, 1] <= fold < full_turn[snap, 1]


def test_sweep_below_threshold_never_snaps(full_turn):
    robot, translation, lam = two_tube_near_threshold(0.9)
    result = cj.sweep(robot, full_turn, translation)
    assert result.snap_indices.size == 0
    assert bool(np.all(result.stable))
    relative = np.asarray(result.tip_twist[:, 1] - result.tip_twist[:, 0])
    assert np.all(np.diff(relative) > 0)  # the S-curve is a monotone function
    # The smallest margin along the path is the planar one at pi (closed form).
    np.testing.assert_allclose(
        np.min(result.stability_margin), closed_form_margin(lam, 0.1, 0.0), atol=1e-6
    )


@pytest.mark.parametrize("fraction", [0.95, 1.05])
def test_sampled_design_test_agrees_with_closed_form(fraction):
    robot, translation, lam = two_tube_near_threshold(fraction)
    check = cj.snap_free(robot, translation[None], rotations_per_tube=4)
    assert check.snap_free == (fraction < 1)
    np.testing.assert_allclose(check.worst_margin, closed_form_margin(lam, 0.1, 0.0), atol=1e-6)


def test_cli_sweep_reports_the_snap_of_the_python_api(tmp_path, full_turn):
    from click.testing import CliRunner

    from cannula_jax._cli import cli

    fraction = 1.3
    robot, translation, _ = two_tube_near_threshold(fraction)
    kappa = float(robot.tubes[0].precurvature.curvatures[0])
    tube = (
        "[[tube]]\nouter_diameter_mm = 2.0\ninner_diameter_mm = 1.0\nyoungs_modulus_gpa = 50\n"
        f"poisson_ratio = 0.3\nlength_mm = 100\nprecurvature = {{ kind = 'arc', "
        f"curvature_per_m = {kappa!r} }}\n"
    )
    path = tmp_path / "two_tubes.toml"
    path.write_text("idealised_nesting = true\n" + tube + tube)
    result = CliRunner().invoke(cli, ["sweep", str(path), "--points", "121", "--back", "--json"])
    assert result.exit_code == 0, result.output
    import json

    record = json.loads(result.output)
    expected = cj.sweep(robot, full_turn, translation)
    (snap,) = expected.snap_indices
    assert record["forward"]["snap_at_deg"] == pytest.approx([np.rad2deg(full_turn[snap, 1])])
    # Sweeping back snaps at the mirror angle: hysteresis.
    assert record["back"]["snap_at_deg"] == pytest.approx([360 - np.rad2deg(full_turn[snap, 1])])
    assert record["forward"]["all_stable"] and record["back"]["all_stable"]
