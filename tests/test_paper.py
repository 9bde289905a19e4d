"""The figures of Rucker & Webster (2009), Sec. IV, and what the paper's robot asks of a solver."""

import jax.numpy as jnp
import numpy as np
from helpers import assert_close, first_starts, idealised_robot, tube

import cannula_jax as cj


def test_fig2_evenly_spaced_tubes_are_straight(paper_robot):
    # Fig. 2: 0, 120, -120 deg cancel: the trivial solution theta_i(s) = theta_i(0).
    sol = cj.solve(paper_robot, cj.examples.PAPER_FIG2_ROTATION)
    assert bool(sol.converged)
    assert_close("base_torque", sol.base_torque, np.zeros(3), atol=1e-10)
    assert_close("position[:, :2]", sol.position[:, :2], 0.0, atol=1e-12)
    assert_close("tip_position", sol.tip_position, [0.0, 0.0, 0.1], atol=1e-12)


def test_fig3_torques_and_tip(paper_robot):
    sol = cj.solve(paper_robot, cj.examples.PAPER_FIG3_ROTATION)
    # Torques printed by the paper are -0.36, -0.16, 0.52 N m; the four-digit values
    # and the tip come from the independent computation.
    assert_close("base_torque", sol.base_torque, [-0.3589, -0.1598, 0.5187], atol=6e-5)
    assert_close("base_torque (paper)", sol.base_torque, [-0.36, -0.16, 0.52], atol=5e-3)
    assert_close("tip_position", sol.tip_position * 1e3, [31.897, -41.713, 76.601], atol=1e-3)


def test_fig4_twist_starts_at_base_angles_and_relaxes(paper_robot):
    rotation = cj.examples.PAPER_FIG3_ROTATION
    sol = cj.solve(paper_robot, rotation)
    # No transmission: psi_i(0) is the base angle.
    assert_close("twist[0]", sol.twist[0], rotation, atol=1e-14)
    # Circular tubes: psi_i' = m_i / GJ_i, and the free ends carry no torsional moment,
    # so the slope is zero at the tip.
    GJ = paper_robot.torsional_stiffness
    slope_tip = sol.torque[-1] / GJ
    assert_close("twist slope at tip", slope_tip, 0.0, atol=1e-9)
    slope_base = sol.base_torque / GJ
    assert np.all(np.abs(np.asarray(slope_base)) > 1.0)  # they do twist (1/m)
    # They relax towards each other: the spread of the angles shrinks along s.
    spread = np.ptp(np.asarray(sol.twist), axis=1)
    assert spread[-1] < spread[0]


def test_further_starts_are_screened_on_the_coarse_discretisation(paper_robot, test_robot):
    # solve_batch screens the further lumped-model starts of strongly coupled robots by
    # Newton on the coarse discretisation and runs on the fine one only those that end on a
    # stable root there. The branch choice must not change: solve runs every further start
    # on the fine discretisation, and both must keep the same equilibrium and see the same
    # other stable ones (`multistable`), element for element.
    from cannula_jax._guess import STRONG_COUPLING, coupling_angle, coupling_bound
    from cannula_jax._solve import prepare

    # The static bound that decides whether a robot's batches compile the screen: the
    # second-largest bending angle of its tubes, pi/2 for the paper robot's three
    # quarter-circle tubes (closed form), and a bound of every section's coupling angle.
    assert_close("coupling bound", coupling_bound(paper_robot), np.pi / 2, atol=1e-6)
    assert coupling_bound(test_robot) < STRONG_COUPLING
    rng = np.random.default_rng(5)
    for translation in -rng.uniform(0.0, 0.03, (4, 3)):
        for robot in (paper_robot, test_robot):
            secs = prepare(robot, jnp.zeros(3), jnp.asarray(translation), None)[-1]
            assert float(coupling_angle(secs)) <= coupling_bound(robot) + 1e-12

    count = 40
    rotations = rng.uniform(-np.pi, np.pi, (count, 3))
    translations = np.zeros((count, 3))
    # In chunks of 6: the program that the test above compiled (the suite's time is mostly
    # compiles).
    out = cj.solve_batch(paper_robot, rotations, translations, chunk_size=6)
    multistable = 0
    for k in range(count):
        one = cj.solve(paper_robot, jnp.asarray(rotations[k]), jnp.zeros(3), throw=False)
        assert bool(one.stable) == bool(out.stable[k])
        assert bool(one.multistable) == bool(out.multistable[k])
        assert_close("tip_position", out.tip_position[k], one.tip_position, atol=1e-9)
        multistable += bool(one.multistable)
    # Some of them have another stable equilibrium, which only a further start finds.
    assert multistable >= 2


def test_fig5_mirrored_helices_stay_in_the_xz_plane():
    # Two helices mirrored about the x-z plane: curvature k, torsion +t and -t, rotations
    # a and pi - a. The mirror symmetry forces a planar shape and opposite torques.
    k, t, a = 10.0, 5.0, 0.3
    robot = idealised_robot([tube(precurvature=cj.Helix(k, t)), tube(precurvature=cj.Helix(k, -t))])
    sol = cj.solve(robot, jnp.array([a, np.pi - a]))
    assert bool(sol.converged)
    assert np.max(np.abs(np.asarray(sol.position[:, 1]))) < 1e-12
    assert_close("base_torque sum", jnp.sum(sol.base_torque), 0.0, atol=1e-12)
    assert abs(float(sol.base_torque[0])) > 1e-3


def test_strongly_coupled_blocks_polish_on_the_fine_discretisation(paper_robot, test_robot):
    # The paper robot's three tubes overlap along their whole curved length (0.1 m at
    # pi/2 / 0.1 1/m at zero translation), so every section's second-largest bending angle
    # is pi/2 (closed form): above STRONG_COUPLING. There two coarse steps per section leave
    # the coarse root about 1e-3 from the fine one, and the polish's fine chord step brings
    # the first start an order of magnitude or more closer; solve_batch, which takes that
    # path, still returns solve's equilibria.
    from cannula_jax._guess import STRONG_COUPLING, coupling_angle
    from cannula_jax._solve import prepare

    rng = np.random.default_rng(12)
    rotations = rng.uniform(-np.pi, np.pi, (6, 3))
    translations = np.zeros((6, 3))
    _, coarse, fine, angle = first_starts(paper_robot, rotations, translations)
    np.testing.assert_allclose(angle, np.pi / 2, rtol=1e-12)
    assert np.pi / 2 > STRONG_COUPLING
    # The staggered test robot's blocks keep the coarse polish alone.
    _, _, _, _, secs = prepare(
        test_robot, jnp.zeros(3), jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION), None
    )
    assert float(coupling_angle(secs)) < STRONG_COUPLING

    out = cj.solve_batch(paper_robot, rotations, translations)
    root = np.asarray(out.base_twist_rate)
    first = np.asarray(out.start) == 0
    assert first.sum() >= 4
    away = lambda x: np.max(np.abs(np.asarray(x) - root) / (1 + np.abs(root)), axis=1)  # noqa: E731
    assert np.median(away(coarse)[first]) > 1e-4  # the coarse root is a Newton step off
    assert np.median(away(fine)[first]) < 1e-1 * np.median(away(coarse)[first])
    for k in range(6):
        one = cj.solve(paper_robot, jnp.asarray(rotations[k]), jnp.zeros(3), throw=False)
        assert bool(one.stable) == bool(out.stable[k])
        assert_close("tip_position", out.tip_position[k], one.tip_position, atol=1e-9)
        assert_close("base_torque", out.base_torque[k], one.base_torque, atol=1e-9)
