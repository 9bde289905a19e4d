"""External loads (Rucker, Jones & Webster 2010): a tip force and moment, and gravity.

Every expectation is independent of the package: beam theory (Euler--Bernoulli, the
elliptic-integral and the collocated planar elastica, Euler's column), the loaded reference
cases (another implementation), SciPy on the same equations
(`benchmarks.baselines.shooting_loaded`), statics (the base reaction balances the loads),
virtual work (the elastic energy changes by the work of the loads), symmetry (a rigid
rotation about z), Maxwell--Betti reciprocity, central differences, a closed-form critical
compression of two tubes at pi (the linearised twist--bending problem) and an independent
discrete second variation of the energy.

Compilations (10-40 s each here) are shared: every 3-tube robot below has the structure of
`helpers.loaded_test_robot()` (Arc precurvatures, Poisson ratios, densities) and is solved
with the same keywords (`tip_force`, `tip_moment`, `gravity`, no guess); every two-tube
solve passes an `initial_guess`. The derivatives through `jax.jacfwd`/`jax.jacrev`/
`jax.grad` of `solve` cost 100-140 s of compilation each and are marked `slow`.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.optimize
from helpers import (
    NITINOL_DENSITY,
    as_array,
    assert_close,
    elliptic_elastica,
    loaded_reference_robot,
    loaded_test_robot,
    reference_cases,
    rotation_vector,
    rotation_z,
    straight_bundle,
    two_tube_near_threshold,
)

import cannula_jax as cj
from benchmarks import baselines

LOADED_CASES = [c for c in reference_cases() if "loaded" in c["tags"]]
TRANSLATION = as_array(cj.examples.TEST_ROBOT_TRANSLATION)
ZERO = np.zeros(3)
G = 9.81

# Loaded configurations of the test robot (rotation, translation, tip force, tip moment,
# gravity): weight and a tip force; a tip moment with gravity along x; a large force.
CONFIGS = [
    ([0.3, -1.0, 2.0], [-0.12, -0.10, -0.08], [0.02, -0.01, -0.03], ZERO, [0.0, -G, 0.0]),
    ([-2.0, 0.7, 1.2], [-0.14, -0.11, -0.09], [-0.05, 0.03, 0.01], [1e-3, -5e-4, 8e-4], [G, 0, 0]),
    ([1.0, 2.5, -0.5], [-0.10, -0.08, -0.07], [0.0, 0.15, -0.05], ZERO, [0.0, 0.0, -G]),
]


def solve(robot, rotation, translation, f=ZERO, l=ZERO, g=ZERO, **kwargs):
    """`cj.solve` with every load given (one compilation per robot structure)."""
    return cj.solve(
        robot,
        as_array(rotation),
        as_array(translation),
        tip_force=as_array(f),
        tip_moment=as_array(l),
        gravity=as_array(g),
        **kwargs,
    )


@pytest.fixture(scope="module")
def robot():
    return loaded_test_robot()


@pytest.fixture(scope="module")
def bundle():
    return straight_bundle(span=0.1)


def bundle_properties(robot):
    EI = float(np.sum(robot.bending_stiffness))
    weight = NITINOL_DENSITY * sum(float(t.area) for t in robot.tubes)  # kg/m
    return EI, weight


# --- Beam theory: a straight cantilever ---------------------------------------------------


def test_cantilever_under_its_own_weight(bundle):
    # q L^4 / (8 EI) with q = g sum(rho_i A_i): 73 micrometres, 7e-4 of the span, so the
    # geometric nonlinearity is ~1e-6 of the deflection. Only s >= 0 hangs (the tubes reach
    # 30-150 mm behind s = 0, held by the unit).
    robot, translation = bundle
    EI, weight = bundle_properties(robot)
    sol = solve(robot, [0.4, -1.0, 2.0], translation, g=[0.0, -G, 0.0])
    expected = -G * weight * 0.1**4 / (8 * EI)
    assert_close("tip y", sol.tip_position[1], expected, atol=0, rtol=1e-5)  # measured 4e-7
    assert_close("tip x", sol.tip_position[0], 0.0, atol=1e-15)
    # Euler-Bernoulli along the whole span: y(s) = q s^2 (6 L^2 - 4 L s + s^2) / (24 EI)
    s = np.asarray(sol.s)
    line = -G * weight * s**2 * (6 * 0.1**2 - 4 * 0.1 * s + s**2) / (24 * EI)
    assert_close("backbone y", np.asarray(sol.position)[:, 1], line, atol=1e-5 * abs(expected))


def test_small_tip_force_is_the_linear_cantilever(bundle):
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    F = 1e-3  # deflection 4e-4 of the span
    sol = solve(robot, [0.0, 1.0, -2.0], translation, f=[F, 0.0, 0.0])
    assert_close("tip x", sol.tip_position[0], F * 0.1**3 / (3 * EI), atol=0, rtol=1e-5)
    # The tip's rotation-minimising frame F = R Rz(-psi_1) turns about +y by F L^2 / (2 EI).
    frame = np.asarray(sol.tip_rotation) @ rotation_z(-float(sol.twist[-1, 0]))
    expected = [0.0, F * 0.1**2 / (2 * EI), 0.0]
    assert_close("tip angle", rotation_vector(frame), expected, atol=1e-12, rtol=1e-5)


@pytest.mark.parametrize("load", [2.0, 6.0])
def test_large_tip_force_is_the_elliptic_elastica(bundle, load):
    # F L^2 / EI = 2 and 6: the tip turns by 36 and 64 degrees.
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    F = load * EI / 0.1**2
    sol = solve(robot, [0.0, 0.0, 0.0], translation, f=[0.0, -F, 0.0])
    dx, dz = elliptic_elastica(EI, 0.1, F)
    # Measured: 5e-12 m (F L^2/EI = 2), 3e-10 m (6) with the default steps.
    assert_close("tip", sol.tip_position, [0.0, -dx, 0.1 + dz], atol=1e-7)


@pytest.mark.parametrize("axial", [-1.0, 1.0])
def test_oblique_tip_force_is_the_planar_elastica(bundle, axial):
    # A force with a compressive or a pulling component (F L^2 / EI = 3 across, -1 or 1
    # along): the collocated planar elastica of benchmarks.baselines.
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    scale = EI / 0.1**2
    sol = solve(robot, [0.5, 0.0, 0.0], translation, f=[3 * scale, 0.0, axial * scale])
    dx, dz = baselines.planar_elastica_cantilever(EI, 0.1, 3 * scale, axial * scale)
    assert_close("tip", sol.tip_position, [dx, 0.0, 0.1 + dz], atol=1e-7)  # measured 1e-10


# From scratch, Newton at the full load diverges here (F L^2/EI = 3 across and 2 along);
# the search then follows the load up from zero (`_search`'s continuation block).
def test_a_large_oblique_tip_force_is_solved_from_scratch(bundle):
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    scale = EI / 0.1**2
    sol = solve(robot, [0.5, 0.0, 0.0], translation, f=[3 * scale, 0.0, 2 * scale])
    dx, dz = baselines.planar_elastica_cantilever(EI, 0.1, 3 * scale, 2 * scale)
    assert_close("tip", sol.tip_position, [dx, 0.0, 0.1 + dz], atol=1e-7)


def test_tip_moment_bends_a_circular_arc(bundle):
    # A pure moment about +x makes the internal moment constant: an arc of curvature M/EI
    # bending towards -y, exact at any size (here 1 rad).
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    k = 1 / 0.1
    sol = solve(robot, [0.3, 0.0, 0.0], translation, l=[k * EI, 0.0, 0.0])
    s = np.asarray(sol.s)
    arc = np.stack([0 * s, -(1 - np.cos(k * s)) / k, np.sin(k * s) / k], axis=1)
    assert_close("backbone", sol.position, arc, atol=1e-8)
    assert_close("moment", sol.moment, np.tile([k * EI, 0.0, 0.0], (s.size, 1)), atol=1e-10)


def test_stability_margin_of_a_column_is_eulers(bundle):
    # A straight column under a dead compressive tip force P: the Jacobi fields of both
    # bending planes are theta = sin(k s) with k = sqrt(P / EI) and their moments cos(k s),
    # torsion is uncoupled, so the focal determinant is cos(k l)^2, smallest at the tip
    # below Euler's load pi^2 EI / (4 L^2).
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    euler = np.pi**2 * EI / (4 * 0.1**2)
    for fraction in (0.3, 0.9):
        P = fraction * euler
        sol = solve(robot, [0.0, 0.0, 0.0], translation, f=[0.0, 0.0, -P])
        assert sol.stable
        expected = np.cos(np.sqrt(P / EI) * 0.1) ** 2
        assert_close(f"margin at {fraction} P_E", sol.stability_margin, expected, atol=1e-6)


def test_a_column_past_eulers_load_is_unstable(bundle):
    # Both bending planes buckle at once, so the focal determinant cos(k l)^2 touches zero
    # without changing sign; the boundary form (the second variation on the Jacobi fields)
    # has the two negative eigenvalues of an independent second variation.
    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    euler = np.pi**2 * EI / (4 * 0.1**2)
    for fraction in (1.2, 2.5):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", cj.UnstableEquilibriumWarning)
            sol = solve(robot, [0.0, 0.0, 0.0], translation, f=[0.0, 0.0, -fraction * euler])
        assert_close("straight", sol.tip_position, [0.0, 0.0, 0.1], atol=1e-12)
        assert not sol.stable, fraction
        assert sol.stability_margin < 0


def test_boundary_form_of_a_column_is_the_closed_form(bundle):
    # Jacobi fields of a straight column under P: theta = (S x / EI) sin(k s) / k and
    # mu = S x cos(k s) per bending plane, S = EI, so the bending block of H = G^T W J is
    # S^2 sin(k l) cos(k l) / (k EI) on the diagonal; the torsion block of three flush tubes
    # with transmissions is diag(G_i J_i (l - beta_i)).
    from cannula_jax import _integrator, _loads, _shooting, _vector_field

    robot, translation = bundle
    EI, _ = bundle_properties(robot)
    GJ = np.asarray(robot.torsional_stiffness)
    integrator = _integrator.FixedSteps()
    substeps = integrator.substeps(robot)
    rotation = jnp.zeros(3)
    for fraction in (0.5, 1.5):
        P = fraction * np.pi**2 * EI / (4 * 0.1**2)
        loads = _loads.make_loads(
            "test", robot, jnp.asarray([0.0, 0.0, -P]), None, None, jnp.float64
        )
        # The sections know the load (the per-section step rule counts its bending).
        secs = _shooting.stacked_sections(robot, translation, loads)
        field = _vector_field.Field(robot, translation, loads)
        x = jnp.zeros(5)
        shot = _shooting.shoot(
            field, rotation, x, secs, integrator, substeps, tangents=True, kinematics=True
        )
        H = np.asarray(_shooting.boundary_form(field, shot.end, shot.tangents, shot.jacobian))
        k = np.sqrt(P / EI)
        bending = EI * np.sin(k * 0.1) * np.cos(k * 0.1) / k
        expected = np.diag(np.concatenate([GJ * (0.1 - np.asarray(translation)), [bending] * 2]))
        assert_close(f"H at {fraction} P_E", H, expected, atol=1e-8 * np.max(np.abs(expected)))


# --- Independent solutions: the reference cases and SciPy ----------------------------------


@pytest.mark.parametrize("case", LOADED_CASES, ids=[c["name"] for c in LOADED_CASES])
def test_loaded_reference_case(case):
    inputs = case["inputs"]
    (ref,) = case["solutions"]
    sol = solve(
        loaded_reference_robot(case),
        inputs["alpha_rad"],
        inputs["beta_m"],
        f=inputs["tip_force_N"],
        l=inputs["tip_moment_Nm"],
        g=inputs.get("gravity_m_s2", ZERO),
    )
    # Measured at the defaults: tip 4e-11 m, rotation 1.4e-9, torques 4e-13 N m, psi(0)
    # 6e-11 rad, energy 1.2e-10 relative.
    assert_close("tip_position", sol.tip_position, ref["tip_position_m"], atol=1e-6)
    assert_close("tip_rotation", sol.tip_rotation, ref["tip_rotation_matrix"], atol=1e-6)
    assert_close("base_torque", sol.base_torque, ref["base_torques_Nm"], atol=1e-8)
    assert_close("base_twist", sol.base_twist, ref["psi_at_s0_rad"], atol=1e-6)
    if "elastic_energy_J" in ref:
        assert_close("energy", sol.energy, ref["elastic_energy_J"], atol=0, rtol=1e-6)


@pytest.mark.parametrize("config", range(len(CONFIGS)))
def test_scipy_on_the_same_equations(robot, config):
    a, b, f, l, g = CONFIGS[config]
    sol = solve(robot, a, b, f, l, g)
    ref = baselines.shooting_loaded(
        robot,
        a,
        b,
        tip_force=f,
        tip_moment=l,
        gravity=g,
        densities=[NITINOL_DENSITY] * 3,
        tol=1e-11,
    )
    assert ref["success"] and sol.converged
    # Measured: tip <= 4e-11 m, rotation <= 4e-9, torques and base moment <= 1e-11 N m,
    # energy 1e-9 relative.
    assert_close("tip_position", sol.tip_position, ref["tip_position"], atol=1e-6)
    assert_close("tip_rotation", sol.tip_rotation, ref["tip_rotation"], atol=1e-6)
    assert_close("base_torque", sol.base_torque, ref["base_torque"], atol=1e-8)
    assert_close("base_moment", sol.base_moment, ref["base_moment"], atol=1e-8)
    assert_close("base_twist", sol.base_twist, ref["base_twist"], atol=1e-6)
    assert_close("energy", sol.energy, ref["energy"], atol=0, rtol=1e-6)


# --- Identities -------------------------------------------------------------------------


def weight_per_length(robot, gravity):
    """(n, 3) q_i = rho_i A_i g, N/m."""
    return np.outer([NITINOL_DENSITY * float(t.area) for t in robot.tubes], gravity)


@pytest.mark.parametrize("config", [0, 1])
def test_base_force_is_the_tip_force_plus_the_weight_in_front(robot, config):
    a, b, f, l, g = CONFIGS[config]
    sol = solve(robot, a, b, f, l, g)
    # Tube i weighs rho_i A_i g per metre over its part at s >= 0, [0, beta_i + L_i].
    in_front = np.asarray(b) + np.array([float(t.length) for t in robot.tubes])
    expected = np.asarray(f) + in_front @ weight_per_length(robot, g)
    assert_close("base_force", sol.base_force, expected, atol=1e-15)


@pytest.mark.parametrize("config", [0, 1])
def test_base_moment_balances_the_loads_about_the_base(robot, config):
    # m(0) = l + p(l_1) x f + sum_i int_0^{l_i} p x q_i ds: the distal robot's moment balance.
    a, b, f, l, g = CONFIGS[config]
    sol = solve(robot, a, b, f, l, g)
    s, p = np.asarray(sol.s), np.asarray(sol.position)
    tips = np.asarray(b) + np.array([float(t.length) for t in robot.tubes])
    q = weight_per_length(robot, g)
    # The saved points are equally spaced on each section (6 intervals), and tube ends are
    # section ends: Simpson's rule per section. Its error (h^4) is bounded by its
    # difference from the trapezoid rule on the same points (h^2, a far larger error).
    simpson, trapezoid = np.zeros(3), np.zeros(3)
    points = cj.FixedSteps().points_per_section
    for start in range(0, s.size - 1, points):
        x, y = s[start : start + points + 1], p[start : start + points + 1]
        if x[-1] <= x[0]:
            continue
        present = 0.5 * (x[0] + x[-1]) < tips
        integrand = np.cross(y, present.astype(float) @ q)
        simpson += scipy.integrate.simpson(integrand, x=x, axis=0)
        trapezoid += scipy.integrate.trapezoid(integrand, x=x, axis=0)
    bound = np.max(np.abs(simpson - trapezoid))  # measured 3e-8 N m; the identity holds to 2e-11
    expected = np.asarray(l) + np.cross(p[-1], f) + simpson
    assert_close("base_moment", sol.base_moment, expected, atol=bound + 1e-12)
    # The axial part is the sum of the tubes' torsion: base torques no longer sum to zero.
    assert_close("sum of base torques", np.sum(sol.base_torque), sol.base_moment[2], atol=1e-15)


def test_elastic_energy_changes_by_the_work_of_the_loads(robot):
    # At equilibrium the potential E - W is stationary, so along a path of tip forces
    # dE = f . dp + sum_i int q_i . dp (the work of the force and of the weight): with
    # central differences in f, E(f + h d) - E(f - h d) = f . (p+ - p-) + (G+ - G-) + O(h^3),
    # where G = work - f . p(l_1) is the weight's part of `work`.
    a, b, f, _, g = CONFIGS[0]
    d = np.array([0.3, -0.5, 0.8])
    f = np.asarray(f)
    errors = []
    for h in (1e-3, 3e-4):
        plus = solve(robot, a, b, f + h * d, ZERO, g)
        minus = solve(robot, a, b, f - h * d, ZERO, g)
        weight = [s.work - fs @ s.tip_position for s, fs in ((plus, f + h * d), (minus, f - h * d))]
        dE = plus.energy - minus.energy
        dW = f @ (plus.tip_position - minus.tip_position) + weight[0] - weight[1]
        errors.append(abs(dE - dW) / abs(dE))
    # Relative errors measured 4e-5 and 3.8e-6: O(h^2), as central differences are.
    assert errors[0] < 1e-4 and errors[1] < 1e-5
    assert errors[0] / errors[1] == pytest.approx((1e-3 / 3e-4) ** 2, rel=0.05)
    # Clapeyron: for a linear response E = W/2; the loads here bend the tubes by far less
    # than their precurvature, so the energy is dominated by the built-in part instead.


@pytest.mark.parametrize("angle", [0.7, -2.4])
def test_rotating_everything_about_z_rotates_the_shape_rigidly(robot, angle):
    a, b, f, l, g = CONFIGS[1]
    Rz = rotation_z(angle)
    sol = solve(robot, a, b, f, l, g)
    f, l, g = (np.asarray(v, float) for v in (f, l, g))
    turned = solve(robot, np.asarray(a) + angle, b, Rz @ f, Rz @ l, Rz @ g)
    assert_close("position", turned.position, np.asarray(sol.position) @ Rz.T, atol=1e-13)
    assert_close("tip_rotation", turned.tip_rotation, Rz @ sol.tip_rotation, atol=1e-12)
    assert_close("moment", turned.moment, np.asarray(sol.moment) @ Rz.T, atol=1e-14)
    assert_close("base_force", turned.base_force, Rz @ sol.base_force, atol=1e-15)
    assert_close("base_torque", turned.base_torque, sol.base_torque, atol=1e-14)
    assert_close("energy", turned.energy, sol.energy, atol=1e-15)
    assert_close("work", turned.work, sol.work, atol=1e-15)
    assert_close("stability_margin", turned.stability_margin, sol.stability_margin, atol=1e-12)


def test_zero_load_is_the_unloaded_solution(robot, test_robot):
    # The unloaded solve of the same tubes (without densities: they only matter to gravity).
    a, b = [0.3, -1.0, 2.0], TRANSLATION
    loaded = solve(robot, a, b)
    free = cj.solve(test_robot, as_array(a), b)
    for name in ("position", "rotation", "twist", "base_torque", "energy"):
        assert_close(name, getattr(loaded, name), getattr(free, name), atol=1e-13)
    # The unloaded solve reads its margin at its last Newton iterate, within 1e4 Newton
    # tolerances of the root (see `_solve.closing_pass`); the loaded one at the root.
    assert_close("stability_margin", loaded.stability_margin, free.stability_margin, 0, 1e-6)
    assert_close("moment", loaded.moment, free.moment, atol=1e-15)
    assert_close("base_force", loaded.base_force, ZERO, atol=0)
    assert_close("work", loaded.work, 0.0, atol=0)
    assert loaded.stable == free.stable and loaded.residual.shape == (5,)


# --- Derivatives with respect to the loads ---------------------------------------------


def central_pose_differences(pose, w, h):
    """(6, 6) d(tip position, tip rotation vector)/dw by central differences of `pose(w)`."""
    columns = []
    for k in range(w.size):
        e = np.zeros(w.size)
        e[k] = h[k]
        (p1, R1), (p0, R0) = pose(w + e), pose(w - e)
        columns.append(
            np.concatenate([(p1 - p0) / (2 * h[k]), rotation_vector(R1 @ R0.T) / (2 * h[k])])
        )
    return np.stack(columns, axis=1)


def test_compliance_is_the_derivative_of_the_tip_pose(robot):
    a, b, f, l, g = CONFIGS[1]
    C, sol = cj.compliance(
        robot,
        as_array(a),
        as_array(b),
        tip_force=as_array(f),
        tip_moment=as_array(l),
        gravity=as_array(g),
        return_solution=True,
    )
    assert sol.converged and C.shape == (6, 6)

    def pose(w):
        s = solve(robot, a, b, w[:3], w[3:], g)
        return np.asarray(s.tip_position), np.asarray(s.tip_rotation)

    # Steps of 1e-4 N and 1e-5 N m: O(h^2) truncation ~1e-8 of the entries.
    fd = central_pose_differences(pose, np.concatenate([f, l]), [1e-4] * 3 + [1e-5] * 3)
    C = np.asarray(C)
    for block, rows, cols in (("C_pf", 0, 0), ("C_pl", 0, 3), ("C_tf", 3, 0), ("C_tl", 3, 3)):
        actual = C[rows : rows + 3, cols : cols + 3]
        expected = fd[rows : rows + 3, cols : cols + 3]
        # measured: 3e-8 (C_pf, C_tf) to 3e-7 (C_pl, C_tl) of the largest entry of each block
        assert_close(block, actual, expected, atol=1e-6 * np.max(np.abs(expected)))
    # A dead tip moment has no potential, so with one the matrix need not be symmetric (here
    # C_pf is asymmetric by 4e-3 of its largest entry). Without one, the tip force and the
    # weight are conservative and a small wrench's work is f . dp + l . dtheta to first
    # order: C is the inverse of the (projected) Hessian of the potential, symmetric
    # (Maxwell-Betti), and positive definite at a stable equilibrium.
    a, b, f, _, g = CONFIGS[0]
    C, sol = cj.compliance(
        robot,
        as_array(a),
        as_array(b),
        tip_force=as_array(f),
        tip_moment=as_array(ZERO),
        gravity=as_array(g),
        return_solution=True,
    )
    C = np.asarray(C)
    assert_close("C - C^T", C - C.T, np.zeros((6, 6)), atol=1e-7 * np.max(np.abs(C)))  # 2e-9
    assert sol.stable and np.all(np.linalg.eigvalsh(0.5 * (C + C.T)) > 0)


def _tip_position_fd(robot, a, b, f, l, g, which, h):
    """(3, 3) d tip_position / d `which` ("f" or "g") by central differences."""
    columns = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        args = lambda sign: (f + sign * e, g) if which == "f" else (f, g + sign * e)  # noqa: E731
        (fp, gp), (fm, gm) = args(1), args(-1)
        plus, minus = solve(robot, a, b, fp, l, gp), solve(robot, a, b, fm, l, gm)
        columns.append((plus.tip_position - minus.tip_position) / (2 * h))
    return np.stack(columns, axis=1)


@pytest.mark.slow  # ~100 s of compilation; cj.compliance covers forward mode by default
def test_jacfwd_of_solve_in_the_tip_force_and_gravity(robot):
    a, b, f, l, g = (np.asarray(v, float) for v in CONFIGS[0])

    def tip(f, g):
        return solve(robot, a, b, f, l, g).tip_position

    Jf, Jg = jax.jacfwd(tip, argnums=(0, 1))(as_array(f), as_array(g))
    # Central differences with steps of 1e-4 N and 1e-2 m/s^2: O(h^2) ~ 1e-7 of the entries.
    for name, J, fd in (
        ("d tip / d f", Jf, _tip_position_fd(robot, a, b, f, l, g, "f", 1e-4)),
        ("d tip / d g", Jg, _tip_position_fd(robot, a, b, f, l, g, "g", 1e-2)),
    ):
        assert_close(name, J, fd, atol=1e-6 * np.max(np.abs(fd)))


@pytest.mark.slow  # ~100-140 s of compilation each
def test_jacrev_and_grad_of_solve_in_the_tip_force_and_gravity(robot):
    a, b, f, l, g = (np.asarray(v, float) for v in CONFIGS[0])
    Jf = jax.jacrev(lambda f: solve(robot, a, b, f, l, g).tip_position)(as_array(f))
    fd = _tip_position_fd(robot, a, b, f, l, g, "f", 1e-4)
    assert_close("d tip / d f", Jf, fd, atol=1e-6 * np.max(np.abs(fd)))
    w = np.array([0.2, -1.0, 0.5])
    grad = jax.grad(lambda g: solve(robot, a, b, f, l, g).tip_position @ w)(as_array(g))
    fd = w @ _tip_position_fd(robot, a, b, f, l, g, "g", 1e-2)
    assert_close("grad of w . tip in g", grad, fd, atol=1e-6 * np.max(np.abs(fd)))


# --- Input validation -----------------------------------------------------------------


@pytest.mark.parametrize(
    "call",
    [
        lambda r, a, b, g: cj.solve(r, a, b, gravity=g),
        lambda r, a, b, g: cj.solve_batch(r, a[None], b[None], gravity=g),
        lambda r, a, b, g: cj.compliance(r, a, b, gravity=g),
        lambda r, a, b, g: cj.tip_jacobian(r, a, b, gravity=g),
        lambda r, a, b, g: cj.sweep(r, a[None], b, gravity=g),
        lambda r, a, b, g: cj.equilibria(r, a, b, gravity=g),
        lambda r, a, b, g: cj.inverse_kinematics(r, jnp.array([0.0, 0.0, 0.1]), gravity=g),
    ],
    ids=["solve", "solve_batch", "compliance", "tip_jacobian", "sweep", "equilibria", "ik"],
)
def test_gravity_without_a_density_names_the_tube(robot, test_robot, call):
    mixed = cj.Robot((robot.tubes[0], test_robot.tubes[1], robot.tubes[2]))
    with pytest.raises(ValueError, match=r"tube 2 has none"):
        call(mixed, jnp.zeros(3), TRANSLATION, jnp.array([0.0, -G, 0.0]))


# --- Stability under load: two tubes at pi, pushed past their threshold ----------------------


def critical_compression(EI, GJ, kappa, length):
    r"""The dead compressive tip force at which two equal, fully overlapping tubes at a
    relative rotation of pi (no transmissions) lose stability.

    They are straight. With $\psi_1 = \delta_1$, $\psi_2 = \pi + \delta_2$ and the
    backbone's curvature $U$ in the rotation-minimising frame, $e^{i\psi_1} +
    e^{i\psi_2} \approx i\theta$ with $\theta = \delta_1 - \delta_2$, so the relative twist
    couples only to the out-of-plane bending angle $\phi$ ($\phi' = U_y$); the tip sinks by
    $\tfrac12\int\phi^2$ and a force $P$ works on it. The second variation of the potential
    is

    $$\int \tfrac14 GJ\,\theta'^2 + EI\,\phi'^2 - EI\kappa\,\theta\,\phi' -
    \tfrac12 P\,\phi^2\,ds,\qquad \theta(0) = \phi(0) = 0,$$

    with Euler--Lagrange equations $\theta'' = -2(EI\kappa/GJ)\,\phi'$, $2\phi'' =
    \kappa\theta' - (P/EI)\,\phi$ and natural conditions $\theta'(L) = 0$, $2\phi'(L) =
    \kappa\theta(L)$. It first becomes singular (a conjugate point at $L$) at the root of
    the 2x2 determinant of those conditions over the solutions from $s = 0$; at $P = 0$ this
    is $\sqrt\lambda L = \pi/2$, $\lambda = EI\kappa^2/GJ$."""

    def determinant(P):
        A = np.array(
            [
                [0, 1, 0, 0],
                [0, 0, 0, -2 * EI * kappa / GJ],
                [0, 0, 0, 1],
                [0, kappa / 2, -P / (2 * EI), 0],
            ]
        )
        Y = scipy.linalg.expm(A * length)[:, [1, 3]]  # from theta'(0), phi'(0)
        return np.linalg.det(np.stack([Y[1], 2 * Y[3] - kappa * Y[0]]))

    # The first sign change on a grid up to the bundle's Euler load, then refined.
    grid = np.linspace(0.0, np.pi**2 * 2 * EI / (4 * length**2), 200)
    values = np.array([determinant(P) for P in grid])
    k = int(np.flatnonzero(np.sign(values[1:]) != np.sign(values[:-1]))[0])
    return scipy.optimize.brentq(determinant, grid[k], grid[k + 1], xtol=1e-14)


def _so3_exp(w):
    """exp(hat w) by Rodrigues' series in |w|^2 (|w| <= 0.05 here: exact to round-off)."""
    t = w @ w
    a = 1 - t / 6 * (1 - t / 20 * (1 - t / 42 * (1 - t / 72)))
    b = 0.5 * (1 - t / 12 * (1 - t / 30 * (1 - t / 56 * (1 - t / 90))))
    z = jnp.zeros_like(w[0])
    W = jnp.stack(
        [jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]), jnp.stack([-w[1], w[0], z])]
    )
    return jnp.eye(3, dtype=w.dtype) + a * W + b * (W @ W)


ELEMENTS = 60


def _discrete_potential(z, params):
    r"""The potential of tubes fully overlapping on $[0, L]$ (constant curvatures, no
    transmissions, $\psi_i(0) = \alpha_i$) under a dead tip force, discretised on its own:
    $z$ = the twist angles at the nodes $1..N$ and the backbone's curvature $U$ (two
    components in the rotation-minimising frame) on each element;
    $\sum_e h\sum_i \tfrac12E_iI_i|U_e - \kappa_i e^{i\bar\psi_i}|^2 + \tfrac12G_iJ_i
    (\Delta\psi_i/h)^2 - f\cdot p_N$, frames by exact rotations, positions by midpoints."""
    EI, GJ, kappa, alpha, f, L = params
    n, N = EI.shape[0], ELEMENTS
    h = L / N
    psi = jnp.concatenate([alpha[:, None], z[: n * N].reshape(n, N)], axis=1)
    U = z[n * N :].reshape(N, 2)
    mid = 0.5 * (psi[:, 1:] + psi[:, :-1])
    bending = (U[None, :, 0] - kappa[:, None] * jnp.cos(mid)) ** 2 + (
        U[None, :, 1] - kappa[:, None] * jnp.sin(mid)
    ) ** 2
    energy = 0.5 * h * jnp.sum(EI[:, None] * bending)
    energy = energy + 0.5 * h * jnp.sum(GJ[:, None] * (jnp.diff(psi, axis=1) / h) ** 2)

    def element(carry, u):
        F, p = carry
        half = _so3_exp(0.5 * h * jnp.concatenate([u, jnp.zeros(1, u.dtype)]))
        middle = F @ half
        return (middle @ half, p + h * middle[:, 2]), None

    (_, p), _ = jax.lax.scan(element, (jnp.eye(3, dtype=z.dtype), jnp.zeros(3, z.dtype)), U)
    return energy - f @ p


@jax.jit
def _discrete_gradient_and_hessian(z, params):
    return jax.grad(_discrete_potential)(z, params), jax.hessian(_discrete_potential)(z, params)


def second_variation(robot, rotation, solution, tip_force):
    """The smallest eigenvalue of the discrete potential's Hessian at its equilibrium near
    `solution` (found by Newton from `solution` sampled on the elements), and the largest
    gradient entry there."""
    EI, GJ = np.asarray(robot.bending_stiffness), np.asarray(robot.torsional_stiffness)
    kappa = np.array([float(t.precurvature.curvatures[-1]) for t in robot.tubes])
    L = float(robot.tubes[0].length)
    s, twist = np.asarray(solution.s), np.asarray(solution.twist)
    nodes = np.linspace(0.0, L, ELEMENTS + 1)
    centres = 0.5 * (nodes[1:] + nodes[:-1])
    psi = np.stack([np.interp(nodes[1:], s, twist[:, i]) for i in range(twist.shape[1])])
    # The frame F = R Rz(-psi_1), the bending moment mu = (F^T m)_xy and the curvature
    # U = (mu + sum_i E_i I_i kappa_i (cos psi_i, sin psi_i)) / sum_i E_i I_i.
    F = np.asarray(solution.rotation) @ np.stack([rotation_z(-t) for t in twist[:, 0]])
    mu = np.einsum("kji,kj->ki", F, np.asarray(solution.moment))[:, :2]
    w = EI * kappa
    U = (mu + np.stack([np.cos(twist) @ w, np.sin(twist) @ w], axis=1)) / EI.sum()
    U = np.stack([np.interp(centres, s, U[:, 0]), np.interp(centres, s, U[:, 1])], axis=1)
    params = tuple(as_array(v) for v in (EI, GJ, kappa, rotation, tip_force, L))
    z0 = as_array(np.concatenate([psi.ravel(), U.ravel()]))
    z = z0
    for _ in range(4):  # Newton on the discrete equilibrium equations
        gradient, hessian = _discrete_gradient_and_hessian(z, params)
        z = z - jnp.linalg.solve(hessian, gradient)
    gradient, hessian = _discrete_gradient_and_hessian(z, params)
    return float(np.linalg.eigvalsh(np.asarray(hessian))[0]), float(jnp.max(jnp.abs(gradient)))


@pytest.fixture(scope="module")
def pair():
    robot, translation, lam = two_tube_near_threshold(0.8)
    EI, GJ = float(robot.bending_stiffness[0]), float(robot.torsional_stiffness[0])
    kappa = float(robot.tubes[0].precurvature.curvatures[0])
    return dict(
        robot=robot,
        translation=translation,
        lam=lam,
        critical=critical_compression(EI, GJ, kappa, 0.1),
        at_pi=as_array([0.0, np.pi]),
    )


def solve_pair(pair, tip_force, guess=None):
    """The two-tube equilibrium that Newton reaches from `guess` (default: the straight
    one, zero twist rates and base moment): one compilation for all."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cj.UnstableEquilibriumWarning)
        return cj.solve(
            pair["robot"],
            pair["at_pi"],
            pair["translation"],
            tip_force=as_array(tip_force),
            initial_guess=jnp.zeros(4) if guess is None else guess,
            branch="nearest",
        )


def test_compression_destabilises_the_tubes_at_pi_at_the_closed_form_load(pair):
    # Below their threshold (lambda L^2 = 0.8 (pi/2)^2) the tubes at pi are stable and
    # unique; a dead compressive tip force (in the plane of the precurvatures) lowers the
    # margin to zero at the closed-form critical load, 6.52 N (a third of the bundle's
    # Euler load, 18.2 N).
    unloaded = solve_pair(pair, ZERO)
    closed_form = np.cos(np.sqrt(pair["lam"]) * 0.1)  # the unloaded margin at pi
    assert_close("margin at zero load", unloaded.stability_margin, closed_form, atol=1e-6)  # 6e-8
    critical = pair["critical"]
    # The margin's zero, from the cubic through four loads around it (not a root finder: at
    # the fold itself Newton's Jacobian is singular).
    loads = critical * np.array([0.98, 0.99, 1.01, 1.02])
    margins = [float(solve_pair(pair, [0.0, 0.0, -P]).stability_margin) for P in loads]
    roots = np.roots(np.polyfit(loads / critical - 1, margins, 3))
    found = critical * (1 + roots[np.argmin(np.abs(roots))].real)
    assert found == pytest.approx(critical, rel=1e-4)  # measured 7e-7
    below = solve_pair(pair, [0.0, 0.0, -0.99 * critical])
    above = solve_pair(pair, [0.0, 0.0, -1.01 * critical])
    assert below.stable and not above.stable
    for sol in (below, above):  # still the straight state
        assert_close("straight", sol.tip_position, [0.0, 0.0, 0.1], atol=1e-12)
    # A pull stabilises.
    assert solve_pair(pair, [0.0, 0.0, 2.0]).stability_margin > closed_form


@pytest.fixture(scope="module")
def buckled(pair):
    force = as_array([0.0, 0.0, -1.25 * pair["critical"]])
    return force, cj.equilibria(pair["robot"], pair["at_pi"], pair["translation"], tip_force=force)


def test_past_the_critical_load_two_stable_buckled_states_flank_an_unstable_straight_one(
    pair, buckled
):
    _, eq = buckled
    assert eq.stable.shape == (3,)
    straight = int(np.argmin(np.abs(np.asarray(eq.tip_position[:, 0]))))
    sides = [i for i in range(3) if i != straight]
    # The straight state is the unstable saddle between the buckled pair: highest potential
    # energy (sorted first to last), negative margin, untwisted.
    assert straight == 2 and not eq.stable[straight] and eq.stability_margin[straight] < 0
    assert_close("straight tip", eq.tip_position[straight], [0.0, 0.0, 0.1], atol=1e-12)
    assert_close("straight torques", eq.base_torque[straight], [0.0, 0.0], atol=1e-12)
    # The buckled pair: stable, mirror images (x -> -x, opposite torques), equal potential.
    a, b = sides
    assert eq.stable[a] and eq.stable[b]
    mirrored = np.asarray(eq.tip_position[a]) * np.array([-1.0, 1.0, 1.0])
    assert_close("mirror tips", mirrored, eq.tip_position[b], atol=1e-9)
    assert_close("mirror torques", eq.base_torque[a], -eq.base_torque[b], atol=1e-9)
    assert abs(float(eq.tip_position[a, 0])) > 0.01  # buckled by 2 cm
    assert_close("equal potential", eq.potential_energy[a], eq.potential_energy[b], atol=1e-12)
    assert eq.potential_energy[straight] > eq.potential_energy[a] + 1e-4
    assert_close("margins", eq.stability_margin[a], eq.stability_margin[b], atol=1e-9)


def test_stability_flags_agree_with_an_independent_second_variation(pair, buckled):
    # The smallest eigenvalue of the Hessian of an independently discretised potential (60
    # elements) at each equilibrium: positive iff cj says stable.
    force, eq = buckled
    for i in range(3):
        sol = jax.tree.map(lambda x: x[i], eq)
        smallest, gradient = second_variation(pair["robot"], pair["at_pi"], sol, force)
        assert gradient < 1e-10, "the discrete equilibrium was not found"
        assert (smallest > 0) == bool(sol.stable), f"equilibrium {i}: {smallest}"


def test_a_lateral_force_in_the_plane_of_the_precurvatures_stiffens_the_tubes_at_pi(pair):
    # Unlike a compression, a force across the tubes at pi, in their plane, *raises* the
    # margin: as the backbone bends towards the force, its tip turns into it, and an
    # out-of-plane twist-bending mode has to pull the tip back against it (the force acts as
    # a tension along the bent tip). Independently: the smallest eigenvalue of the discrete
    # second variation grows too.
    margins, smallest = [], []
    for F in (0.0, 2.0, 4.0):
        force = [0.0, F, 0.0]
        sol = solve_pair(pair, force)
        assert sol.stable and abs(float(sol.base_torque[0])) < 1e-12  # planar, untwisted
        margins.append(float(sol.stability_margin))
        smallest.append(second_variation(pair["robot"], pair["at_pi"], sol, as_array(force))[0])
    assert np.all(np.diff(margins) > 0) and np.all(np.diff(smallest) > 0)


def test_load_sweep_past_a_fold_snaps_to_the_other_buckled_state(pair):
    # Rotation held at pi + 0.02 (an imperfect pitchfork that favours buckling towards -x).
    # First compress to 1.25 times the critical load while a lateral force of 0.6 N holds
    # the tubes buckled towards +x, then reverse the lateral force: the +x branch folds and
    # the robot snaps across.
    P, F0 = 1.25 * pair["critical"], 0.6
    t = np.linspace(0.0, 1.0, 20)
    loading = np.stack([F0 + 0 * t, 0 * t, -P * t], axis=1)
    lateral = np.linspace(F0, -F0, 41)[1:]
    reversal = np.stack([lateral, 0 * lateral, -P + 0 * lateral], axis=1)
    forces = np.concatenate([loading, reversal])
    rotations = np.tile([0.0, np.pi + 0.02], (forces.shape[0], 1))
    path = cj.sweep(pair["robot"], rotations, pair["translation"], tip_force=forces)
    assert np.all(path.converged) and np.all(path.stable)
    x = np.asarray(path.solution.tip_position[:, 0])
    (snap,) = path.snap_indices
    start = loading.shape[0]
    assert snap > start  # during the reversal
    assert np.all(x[start:snap] > 0.01) and np.all(x[snap:] < -0.02)  # across, by > 3 cm
    # The followed branch's margin falls towards zero before the fold (here from 0.08 to
    # 0.01 over the last 18 steps of 0.03 N); the new branch's rises again.
    margin = np.asarray(path.stability_margin)
    assert np.all(np.diff(margin[start - 1 : snap]) < 0)
    assert margin[snap - 1] < 0.2 * margin[start - 1]
    assert np.all(np.diff(margin[snap:]) > 0)
    assert np.all(path.continued_margin[start:snap] == path.stability_margin[start:snap])


def test_boundary_form_is_the_hessian_of_the_potential_energy(robot):
    # Along the shooting solutions the potential energy Pi(x) (elastic energy of the
    # states plus the transmissions, minus the work of the loads) has its Hessian at a root
    # equal to the boundary form that the stability test reads from the tangents.
    from cannula_jax import _integrator, _loads, _shooting
    from cannula_jax._solve import prepare

    a, b, f, _, g = CONFIGS[0]
    sol = solve(robot, a, b, f=f, g=g)
    scale = sum(float(t.bending_stiffness) for t in robot.tubes)
    x = jnp.concatenate([sol.base_twist_rate, sol.base_moment[:2] / scale])
    loads = _loads.make_loads("test", robot, jnp.asarray(f), None, jnp.asarray(g), jnp.float64)
    _, _, rotation, field, secs = prepare(robot, jnp.asarray(a), jnp.asarray(b), loads)
    integrator = _integrator.FixedSteps()
    substeps = integrator.substeps(robot)

    def potential(x):
        end = _shooting.shoot(field, rotation, x, secs, integrator, substeps, energy=True).end
        elastic, work = _shooting.total_energy(field, x, end)
        return elastic - work

    # Central differences of the exact gradient (forward mode): 5 s to trace and compile,
    # where the exact Hessian took 21 s (forward over forward) to 34 s (jax.hessian).
    gradient = jax.jit(jax.jacfwd(potential))
    h = 1e-5 * jnp.maximum(jnp.abs(x), 1.0)
    columns = [
        (gradient(x.at[j].add(h[j])) - gradient(x.at[j].add(-h[j]))) / (2 * h[j])
        for j in range(x.size)
    ]
    expected = jnp.stack(columns, axis=1)

    @jax.jit
    def form(x):
        shot = _shooting.shoot(
            field, rotation, x, secs, integrator, substeps, tangents=True, kinematics=True
        )
        return _shooting.boundary_form(field, shot.end, shot.tangents, shot.jacobian)

    H = form(x)
    # Measured: 9.6e-8 relative, the same with h = 1e-4, 2e-5, 1e-5 and with the exact
    # Hessian (forward over forward): the root's tolerance, not the differences.
    assert_close("H", H, expected, atol=1e-6 * float(jnp.max(jnp.abs(expected))))
    assert np.all(np.linalg.eigvalsh(np.asarray(H)) > 0) and sol.stable
