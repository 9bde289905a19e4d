"""solve_batch gives the equilibria of solve, element by element."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close, first_starts, tube, two_tube_near_threshold

import cannula_jax as cj


@pytest.fixture(scope="module")
def batch(test_robot):
    rng = np.random.default_rng(3)
    rotations = rng.uniform(-np.pi, np.pi, (8, 3))
    translations = np.tile(cj.examples.TEST_ROBOT_TRANSLATION, (8, 1))
    translations[1] = [-0.14, -0.11, -0.06]
    translations[5] = [-0.05, -0.10, -0.08]  # invalid: tube 1's base in front of tube 2's
    return rotations, translations, cj.solve_batch(test_robot, rotations, translations)


def test_solve_batch_matches_solve(test_robot, batch):
    rotations, translations, out = batch
    for k in range(8):
        if k == 5:
            continue
        one = cj.solve(
            test_robot, jnp.asarray(rotations[k]), jnp.asarray(translations[k]), throw=False
        )
        assert bool(one.converged) == bool(out.converged[k])
        assert bool(one.stable) == bool(out.stable[k])
        assert_close("tip_position", out.tip_position[k], one.tip_position, atol=1e-9)
        assert_close("tip_rotation", out.tip_rotation[k], one.tip_rotation, atol=1e-8)
        assert_close("base_torque", out.base_torque[k], one.base_torque, atol=1e-9)
        assert_close("energy", out.energy[k], one.energy, atol=1e-12, rtol=1e-8)
        assert_close("stability_margin", out.stability_margin[k], one.stability_margin, atol=1e-8)


def test_coarse_polish_moves_the_first_start_next_to_the_root(test_robot, batch):
    # Newton on two Tsit5 steps per section lands within the discretisations' difference of
    # the fine root (about 1e-6 here), far closer than the rigid guess it starts from.
    rotations, translations, out = batch
    keep = np.array([k for k in range(8) if k != 5 and int(out.start[k]) == 0])
    rigid, polished, _, _ = first_starts(test_robot, rotations[keep], translations[keep])
    root = np.asarray(out.base_twist_rate)[keep]
    far = np.max(np.abs(np.asarray(rigid) - root) / (1 + np.abs(root)), axis=1)
    near = np.max(np.abs(np.asarray(polished) - root) / (1 + np.abs(root)), axis=1)
    assert keep.size >= 4
    assert np.all(near < 1e-4), near
    assert np.all(near < 1e-2 * far), (near, far)


def test_chord_step_with_the_jacobian_at_its_point_is_the_newton_step(test_robot):
    # The polish's chord steps keep an earlier Jacobian and integrate no tangents; given
    # the Jacobian at their own point they are Newton's step, and repeated they converge
    # (linearly) to the same root as Newton.
    from cannula_jax._guess import start_table
    from cannula_jax._integrator import FixedSteps, static_substeps
    from cannula_jax._shooting import chord_step, newton_step
    from cannula_jax._solve import PRIMARY_STARTS, prepare

    integrator = FixedSteps(steps=2)
    substeps = static_substeps(integrator, test_robot)
    rotation = jnp.array([0.4, -1.1, 2.3])
    translation = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    _, _, rotation, field, secs = prepare(test_robot, rotation, translation, None)
    x = start_table(field, rotation, secs, integrator, substeps, PRIMARY_STARTS)[0][0]
    tol = jnp.asarray(1e-12)

    @jax.jit
    def run(x):
        newton = newton_step(field, rotation, x, secs, integrator, substeps, tol, tol, energy=False)
        chord, finite, _ = chord_step(field, rotation, x, secs, integrator, substeps, newton[6])
        y, jac = newton[0], newton[6]
        for _ in range(8):
            y = chord_step(field, rotation, y, secs, integrator, substeps, jac)[0]
        root = x
        for _ in range(8):
            root = newton_step(field, rotation, root, secs, integrator, substeps, tol, tol)[0]
        return newton[0], chord, finite, y, root

    newton, chord, finite, chords, root = run(x)
    assert bool(finite)
    assert np.max(np.abs(np.asarray(root - x))) > 1e-2  # the start is not the root
    np.testing.assert_allclose(chord, newton, rtol=0, atol=1e-12)
    np.testing.assert_allclose(chords, root, rtol=0, atol=1e-8)


def test_solve_batch_flags_an_invalid_element(batch):
    _, _, out = batch
    assert not bool(out.converged[5])
    assert int(out.result._value[5]) == int(cj.RESULTS.invalid_actuation._value)
    assert np.all(np.isnan(np.asarray(out.tip_position[5])))
    assert bool(jnp.all(jnp.delete(out.converged, 5)))


def test_roots_meet_the_newton_tolerance(test_robot, batch):
    # A start may end on the step whose successor is predicted below the tolerance
    # (`_search`): the root it returns must still be one that Newton's own test accepts.
    # One Newton step from it (a warm `solve`) is then below 1e-10 (1/m) and is the only
    # step taken.
    rotations, translations, out = batch
    for k in range(8):
        if k == 5:
            continue
        x = out.base_twist_rate[k]
        again = cj.solve(
            test_robot,
            jnp.asarray(rotations[k]),
            jnp.asarray(translations[k]),
            initial_guess=x,
            branch="nearest",
        )
        assert int(again.num_steps) == 1
        tolerance = 1e-10 * (1.0 + np.abs(np.asarray(x)))
        assert np.all(np.abs(np.asarray(again.base_twist_rate - x)) <= tolerance)
    assert float(np.nanmax(np.abs(np.asarray(out.residual)))) <= 1e-10


def test_the_narrow_tail_loop_changes_no_answer(test_robot, batch):
    # 32 lanes finish their last configurations on a loop of 4 (`_search.TAIL_FACTOR`);
    # each configuration's Newton iterates are its own, so every answer is the one of the
    # 8-lane run of the fixture.
    rotations, translations, out = batch
    reps = 4
    wide = cj.solve_batch(
        test_robot, np.tile(rotations, (reps, 1)), np.tile(translations, (reps, 1)), lanes=32
    )
    for name in ("tip_position", "base_torque", "stability_margin", "num_steps", "converged"):
        expected = np.concatenate([np.asarray(getattr(out, name), float)] * reps)
        assert_close(name, np.asarray(getattr(wide, name), float), expected, atol=1e-12)


@pytest.mark.slow  # duplicated by a faster test; run with -m slow
def test_variational_jacobian_is_the_derivative_of_the_tip_conditions(test_robot):
    # The tangents integrated with the field's own linearisation must equal forward-mode
    # autodiff of the same discrete tip conditions, loaded and unloaded.
    from cannula_jax import _loads, _shooting, _vector_field

    rotation = jnp.array([0.3, -1.2, 2.0])
    translation = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    secs = _shooting.stacked_sections(test_robot, translation)
    integrator = cj.FixedSteps()
    substeps = integrator.substeps(test_robot)
    load = _loads.Loads(jnp.array([0.02, -0.01, 0.03]), jnp.array([0.0, 1e-4, 2e-4]), jnp.zeros(3))
    for loads, x in ((None, [1.5, -0.7, 0.4]), (load, [1.5, -0.7, 0.4, 0.3, -0.2])):
        field = _vector_field.Field(test_robot, translation, loads)

        def conditions(x):
            end = _shooting.shoot(field, rotation, x, secs, integrator, substeps).end
            return _shooting.conditions(field, end)

        x = jnp.asarray(x)
        shot = _shooting.shoot(field, rotation, x, secs, integrator, substeps, tangents=True)
        end, J = shot.end, shot.jacobian
        assert_close("conditions", _shooting.conditions(field, end), conditions(x), atol=1e-12)
        assert_close("jacobian", J, jax.jacfwd(conditions)(x), atol=1e-10, rtol=1e-9)


def test_the_net_torque_is_a_first_integral_and_the_reduced_pass_keeps_margin_and_step(
    test_robot,
):
    # Without loads sum_i m_i is conserved along s (common rotations leave the bending
    # energy alone), so GJ^T J(s) = GJ^T, and the Newton passes' n - 1 torque-free
    # tangents must give the full Jacobian's focal determinant (at every s, hence the
    # same margin) and, from an iterate with zero net torque, the full Newton step.
    from cannula_jax import _shooting, _vector_field

    rotation = jnp.array([0.3, -1.2, 2.0])
    translation = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    secs = _shooting.stacked_sections(test_robot, translation)
    integrator = cj.FixedSteps()
    substeps = integrator.substeps(test_robot)
    field = _vector_field.Field(test_robot, translation)
    GJ = np.asarray(field.GJ)

    def shot(x, reduced):
        return _shooting.shoot(
            field, rotation, x, secs, integrator, substeps, tangents=True, reduced=reduced
        )

    x = jnp.array([1.5, -0.7, 0.4])  # net torque far from zero
    full, reduced = shot(x, False), shot(x, True)
    J, J_hat = np.asarray(full.jacobian), np.asarray(reduced.jacobian)
    net = GJ @ np.asarray(x)
    assert_close("net torque at the tip", np.sum(full.end.torque), net, atol=0, rtol=1e-12)
    assert_close("GJ^T J", GJ @ J, GJ, atol=0, rtol=1e-12)
    assert reduced.tangents.torque.shape == (2, 3)
    assert_close("margin", reduced.margin, full.margin, atol=0, rtol=1e-10)
    assert_close("det", np.linalg.det(J_hat), np.linalg.det(J), atol=0, rtol=1e-10)
    r = np.asarray(_shooting.conditions(field, full.end))
    # From anywhere, the step lands on the plane of zero net torque.
    assert abs(GJ @ (np.asarray(x) - np.linalg.solve(J_hat, r))) < 1e-12 * np.sum(GJ)
    # From the plane, it is Newton's step.
    on_plane = jnp.array([1.5, -0.7, -(GJ[0] * 1.5 - GJ[1] * 0.7) / GJ[2]])
    full, reduced = shot(on_plane, False), shot(on_plane, True)
    r = np.asarray(_shooting.conditions(field, full.end))
    step_full = np.linalg.solve(np.asarray(full.jacobian), r)
    step = np.linalg.solve(np.asarray(reduced.jacobian), r)
    assert_close("Newton step", step, step_full, atol=1e-12, rtol=1e-10)


def test_rigid_guess_from_the_coefficient_matrices_is_the_rigid_integration(test_robot):
    # The rigid guess -grad E_b / GJ from P, Q must equal integrating the torsionally rigid
    # field's moments m_i' = -w_i u_iy along the rigid shape (exactly without torsion, to the
    # integration error with a helix), at any base rotation.
    from cannula_jax import _guess, _integrator, _shooting, _vector_field

    helix = cj.Robot(
        [
            tube(
                0.9e-3, 0.7e-3, 60e9, 0.33, 0.2, cj.Helix(curvature=12.0, torsion=5.0, start=0.12)
            ),
            tube(1.3e-3, 1.1e-3, 60e9, 0.33, 0.14, cj.Arc(curvature=8.0, start=0.09)),
        ]
    )
    cases = [
        (test_robot, cj.examples.TEST_ROBOT_TRANSLATION, cj.FixedSteps(), 1e-12),
        (helix, np.array([-0.05, -0.02]), cj.FixedSteps(steps=48), 1e-9),
    ]
    rng = np.random.default_rng(0)
    for robot, translation, integrator, tol in cases:
        translation = jnp.asarray(translation)
        secs = _shooting.stacked_sections(robot, translation)
        field = _vector_field.Field(robot, translation)
        substeps = integrator.substeps(robot)
        P, Q = _guess.coefficients(field, secs, integrator, substeps)
        for rotation in rng.uniform(-np.pi, np.pi, (4, robot.num_tubes)):
            rotation = jnp.asarray(rotation)
            phi = _guess.actuator_angles(field, rotation)
            y0 = _vector_field.State(cos=jnp.cos(phi), sin=jnp.sin(phi), torque=jnp.zeros_like(phi))
            end, _, _ = _integrator.integrate(
                integrator,
                lambda s, y, sec: field(s, y, sec, rigid=True),
                y0,
                secs,
                substeps=substeps,
            )
            expected = -end.torque / field.GJ
            got = _guess.rigid_guess(field, P, Q, phi)
            assert_close("rigid guess", got, expected, atol=tol * float(jnp.max(jnp.abs(expected))))


def test_lumped_model_sees_two_minima_past_its_closed_form_threshold():
    # Two equal, fully overlapping arcs at a relative rotation of pi: the lumped energy
    # 1/2 k_1 d_1^2 + 1/2 k_2 d_2^2 + P_12 cos(d_1 - d_2), k_i = G_iJ_i / (L_t + L/2), has
    # its symmetric point as a saddle (and two minima beside it) iff
    # lambda L (L_t + L/2) > 1; both sides of that line, with and without transmissions.
    from cannula_jax import _guess, _integrator, _shooting, _vector_field

    L = 0.1
    for transmission in (0.0, 0.05):
        # The exact snapping threshold is above the lumped one; choose lambda from the
        # lumped line.
        _, _, lam_exact = two_tube_near_threshold(1.0, transmission=transmission)
        lumped = 1.0 / (L * (transmission + L / 2))
        assert lumped < lam_exact
        for factor, expected in ((0.8, 1), (1.25, 2)):
            fraction = factor * lumped / lam_exact
            robot, translation, lam = two_tube_near_threshold(fraction, transmission=transmission)
            assert_close("lambda", lam * L * (transmission + L / 2), factor, atol=1e-9)
            field = _vector_field.Field(robot, translation)
            secs = _shooting.stacked_sections(robot, translation)
            integrator = _integrator.FixedSteps()
            P, Q = _guess.coefficients(field, secs, integrator, integrator.substeps(robot))
            _, valid = _guess.lumped_minima(field, jnp.asarray([0.0, np.pi]), P, Q, 4)
            assert int(np.sum(valid)) == expected, (transmission, factor)


def test_block_start_tables_are_the_per_configuration_tables(test_robot):
    # `solve_batch` runs the lumped search's Newton steps of a block only from its real
    # starts (in rounds, or one round over all rows where they are many); the tables are
    # those of `start_table` per configuration, which runs Newton from every row.
    from cannula_jax import _guess
    from cannula_jax._integrator import FixedSteps, static_substeps
    from cannula_jax._solve import PRIMARY_STARTS, prepare

    integrator = FixedSteps()
    substeps = static_substeps(integrator, test_robot)
    rng = np.random.default_rng(11)
    rotations = jnp.asarray(rng.uniform(-np.pi, np.pi, (12, 3)))
    translations = jnp.asarray(np.tile(cj.examples.TEST_ROBOT_TRANSLATION, (12, 1)))

    def problem(e):
        _, _, rotation, field, secs = prepare(test_robot, rotations[e], translations[e], None)
        return field, rotation, secs

    @jax.jit
    def tables():
        each = jax.vmap(
            lambda e: _guess.start_table(*problem(e), integrator, substeps, PRIMARY_STARTS)
        )(jnp.arange(12))
        block = _guess.start_tables(problem, jnp.arange(12), integrator, substeps, PRIMARY_STARTS)

        def setup(e):
            field, rotation, secs = problem(e)
            P, Q = _guess.coefficients(field, secs, integrator, substeps)
            return (P, Q) + _guess.lumped_setup(field, rotation, P, Q, PRIMARY_STARTS)

        P, Q, phi0, spring, lipschitz, starts, real = jax.vmap(setup)(jnp.arange(12))
        rows = starts.reshape(-1, 3).T
        per = lambda v: jnp.moveaxis(jnp.repeat(v, starts.shape[1], axis=0), 0, -1)  # noqa: E731
        every = _guess.lumped_newton(
            per(P), per(Q), per(phi0), per(spring), jnp.repeat(lipschitz, starts.shape[1]), rows
        ).T.reshape(starts.shape)
        # All rows real: more than half the rounds, so the one round over all rows.
        full = _guess.lumped_newton_compacted(
            P, Q, phi0, spring, lipschitz, starts, jnp.ones_like(real)
        )
        return each, block, real, every, full

    each, block, real, every, full = tables()
    real = np.asarray(real)
    assert 0 < real.sum() < real.size // 2  # the rounds of the block, not the full round
    assert np.any(real.sum(axis=1) > 1)  # some configuration has several grid minima
    np.testing.assert_allclose(block[0], each[0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(block[1], each[1])
    np.testing.assert_allclose(full, every, rtol=0, atol=1e-12)
