"""jit, vmap, grad, warm starts, precurvature kinds."""

import json
import os
import pathlib
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close, tube

import cannula_jax as cj


@pytest.fixture(scope="module")
def batch_solve(test_robot):
    return jax.jit(jax.vmap(lambda a, b: cj.solve(test_robot, a, b, throw=False)))


def test_vmap_matches_a_python_loop(test_robot, batch_solve):
    key = jax.random.PRNGKey(0)
    rotations = jax.random.uniform(key, (4, 3), minval=-np.pi, maxval=np.pi)
    translations = jnp.tile(jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION), (4, 1))
    translations = translations.at[1].set(jnp.array([-0.14, -0.11, -0.06]))
    batch = batch_solve(rotations, translations)
    for k in range(4):
        one = cj.solve(test_robot, rotations[k], translations[k], throw=False)
        assert bool(one.converged) == bool(batch.converged[k])
        assert_close("tip_position", batch.tip_position[k], one.tip_position, atol=1e-12)
        assert_close("base_torque", batch.base_torque[k], one.base_torque, atol=1e-12)


def test_one_invalid_element_does_not_spoil_the_batch(test_robot, batch_solve):
    rotations = jnp.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3], [1.0, -1.0, 0.5]])
    good = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    bad = jnp.array([-0.05, -0.10, -0.08])  # tube 1's base in front of tube 2's
    batch = batch_solve(rotations, jnp.stack([good, bad, good]))
    assert list(np.asarray(batch.converged)) == [True, False, True]
    assert int(batch.result._value[1]) == int(cj.RESULTS.invalid_actuation._value)
    assert np.all(np.isnan(np.asarray(batch.tip_position[1])))
    for k in (0, 2):
        one = cj.solve(test_robot, rotations[k], good)
        assert_close("tip_position", batch.tip_position[k], one.tip_position, atol=1e-12)


def test_invalid_actuation_inside_jit_is_flagged(test_robot):
    f = jax.jit(lambda b: cj.solve(test_robot, jnp.zeros(3), b, throw=False))
    sol = f(jnp.array([-0.12, -0.10, 0.01]))
    assert not bool(sol.converged)
    assert sol.result == cj.RESULTS.invalid_actuation


def test_compiler_options_are_accepted_and_every_compile_path_gives_one_answer(test_robot):
    options = cj.compiler_options()
    assert isinstance(options, dict)
    if options:  # this jaxlib has them: jax.jit takes them as they are
        assert float(jax.jit(lambda x: 2 * x, compiler_options=options)(1.5)) == 3.0
    # solve_batch's options: those of the single solves less the latency-only ones.
    assert set(cj.compiler_options(throughput=True).items()) <= set(options.items())
    a = jnp.array([0.3, -1.0, 2.0])
    b = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    direct = cj.solve(test_robot, a, b).tip_position  # the library's own jit, with options
    # Under a caller's jit the program is the caller's: with traced arguments, and as a
    # closure with none (JAX takes compiler options on a top-level jit only).
    traced = jax.jit(lambda a: cj.solve(test_robot, a, b, throw=False).tip_position)(a)
    closure = jax.jit(lambda: cj.solve(test_robot, a, b, throw=False).tip_position)()
    assert_close("traced", traced, direct, atol=1e-12)
    assert_close("closure", closure, direct, atol=1e-12)


LOOP_KERNEL_SCRIPT = """
import json, os, sys
import cannula_jax as cj
# Before any JAX computation; pinned to one core where the platform can (Linux).
took = cj.enable_loop_kernels(one_core=hasattr(os, "sched_setaffinity"))
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
robot = cj.examples.three_tube_test_robot()
a = jnp.array([0.3, -1.0, 2.0])
b = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
sol = cj.solve(robot, a, b)
# Every thread of the process (JAX's pools started after the call) on one core.
cores = set()
if hasattr(os, "sched_getaffinity"):
    for task in os.listdir("/proc/self/task"):
        with open(f"/proc/self/task/{task}/status") as f:
            line = next(l for l in f if l.startswith("Cpus_allowed_list"))
        cores.add(line.split()[1])
print(json.dumps(dict(took=took, flags=os.environ["XLA_FLAGS"], cores=sorted(cores),
    threads=len(os.listdir("/proc/self/task")) if cores else 0,
    tip=sol.tip_position.tolist(), margin=float(sol.stability_margin),
    jacobian=cj.tip_jacobian(robot, a, b).tolist(), options=cj.compiler_options())))
"""


def test_an_optimisation_level_in_xla_flags_is_left_to_apply():
    # This process's XLA_FLAGS name a level (conftest sets 0): no compile option overrides it.
    assert "--xla_backend_optimization_level=" in os.environ["XLA_FLAGS"]
    assert "xla_backend_optimization_level" not in cj.compiler_options()
    # Without one the latency programs get level 1 (the loop-kernel child below runs so).


def test_loop_kernels_give_the_same_equilibrium_and_only_before_jax_starts(test_robot):
    root = pathlib.Path(__file__).parent.parent
    # The child without the tests' optimisation level: the library's own options apply.
    flags = os.environ.get("XLA_FLAGS", "").split()
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in flags if "xla_backend_optimization_level" not in f)
    done = subprocess.run(
        [sys.executable, "-c", LOOP_KERNEL_SCRIPT],
        check=True,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    child = json.loads(done.stdout.strip().splitlines()[-1])
    if jax.default_backend() == "cpu" and cj._compile._accepts(
        {"xla_backend_optimization_level": 1}
    ):
        assert child["options"]["xla_backend_optimization_level"] == 1
    assert child["took"] is True
    assert "xla_cpu_small_while_loop_byte_threshold=1000000" in child["flags"]
    if hasattr(os, "sched_getaffinity"):
        assert child["threads"] > 1 and len(child["cores"]) == 1 and "," not in child["cores"][0]
        assert "-" not in child["cores"][0]
    # The same program compiled with its loops as kernels: the same numbers to round-off.
    a = jnp.array([0.3, -1.0, 2.0])
    b = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    sol = cj.solve(test_robot, a, b)
    assert_close("tip", np.asarray(child["tip"]), sol.tip_position, atol=1e-12)
    assert_close("margin", child["margin"], sol.stability_margin, atol=0.0, rtol=1e-8)
    jacobian = cj.tip_jacobian(test_robot, a, b)
    assert_close("jacobian", np.asarray(child["jacobian"]), jacobian, atol=1e-9)
    # Here JAX's backend runs already: nothing changes, and the caller is told.
    before = os.environ.get("XLA_FLAGS")
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    with pytest.warns(RuntimeWarning, match="already running"):
        assert cj.enable_loop_kernels(one_core=True) is False
    assert os.environ.get("XLA_FLAGS") == before
    if affinity is not None:
        assert os.sched_getaffinity(0) == affinity  # nothing pinned either
    with pytest.raises(ValueError, match="byte_threshold"):
        cj.enable_loop_kernels(-1)
    with pytest.raises(TypeError, match="one_core"):
        cj.enable_loop_kernels(one_core="yes")


def test_the_step_rule_memo_tells_robots_apart():
    from cannula_jax._integrator import static_substeps

    rule = cj.FixedSteps()
    for curvature in (5.0, 60.0, 5.0, 120.0):  # again after another: the memo's entry
        robot = cj.Robot([tube(length=0.2, precurvature=cj.Arc(curvature))])
        expected = int(np.ceil(np.clip(np.ceil(2.5 * curvature * 0.2), 6, 66) / 6))
        assert static_substeps(rule, robot) == expected


def test_stored_stages_change_nothing_but_the_layout():
    # y'' = -y on [0, 1] from (1, 0): (cos 1, -sin 1). Storing the stages once (a loop
    # boundary) must give the same steps as the fused ones, under vmap and jvp too.
    def end(integrator, y0):
        field = lambda s, y: (y[1], -y[0])  # noqa: E731
        y1, _, _ = integrator.integrate_section(field, y0, 0.0, 1.0, False, 1, False)
        return jnp.stack(y1)

    y0 = (jnp.float64(1.0), jnp.float64(0.0))
    fused, stored = cj.FixedSteps(steps=6), cj.FixedSteps(steps=6, stored_stages=True)
    want = np.array([np.cos(1.0), -np.sin(1.0)])
    assert_close("fused", jax.jit(end, static_argnums=0)(fused, y0), want, atol=1e-8)
    assert_close("stored", jax.jit(end, static_argnums=0)(stored, y0), end(fused, y0), atol=1e-15)
    lanes = (jnp.linspace(0.5, 1.5, 4), jnp.zeros(4))
    many = jax.vmap(lambda a, b: end(stored, (a, b)))(*lanes)
    assert_close("vmap", many, jnp.outer(lanes[0], want), atol=2e-8)
    _, tangent = jax.jvp(lambda a: end(stored, (a, jnp.float64(0.0))), (1.0,), (1.0,))
    assert_close("jvp", tangent, end(fused, y0), atol=1e-15)


def test_per_section_steps_keep_the_saved_points_on_the_closed_form_arc():
    # One tube, straight for 40 mm, then a 60 mm arc of curvature 10 1/m: the rule gives
    # the sections 2 and 2.4 steps (bending angles 0 and 0.6 rad), so most of each
    # section's six saved points lie between step ends. Every point must still be on the
    # closed-form shape, p(s) = (0, -(1 - cos k(s-a))/k, a + sin k(s-a)/k) past a (bending
    # toward -y).
    k, a = 10.0, 0.04
    robot = cj.Robot([tube(length=0.1, precurvature=cj.Arc(k, start=a))])
    default = cj.FixedSteps()
    assert default.per_section
    sol = cj.solve(robot, jnp.zeros(1), jnp.zeros(1), integrator=default)
    s = np.asarray(sol.s)
    bent = np.clip(s - a, 0.0, None)
    want = np.stack(
        [0.0 * s, -(1.0 - np.cos(k * bent)) / k, np.minimum(s, a) + np.sin(k * bent) / k], axis=1
    )
    assert s.shape == (13,)  # s = 0 and six points on each of the two sections
    assert_close("backbone", sol.position, want, atol=2e-8)
    uniform = cj.FixedSteps(per_section=False)
    uniform = cj.solve(robot, jnp.zeros(1), jnp.zeros(1), integrator=uniform)
    assert_close("uniform backbone", uniform.position, want, atol=2e-9)
    # Fewer steps than the uniform rule, so not the same discretisation to round-off.
    assert float(jnp.max(jnp.abs(sol.position - uniform.position))) > 1e-13
    # The estimate (largest coordinate error, by a uniform finer pass) covers the error.
    error = float(jnp.max(jnp.abs(sol.tip_position - want[-1])))
    assert error < float(sol.error_estimate) < 2.0 * error


@pytest.mark.slow  # duplicated by a faster test; run with -m slow
def test_vmap_over_robots_of_the_same_structure():
    make = lambda k: cj.Robot(
        [
            tube(od=1.0e-3, id_=0.8e-3, length=0.2, precurvature=cj.Arc(k, start=0.1)),
            tube(od=1.4e-3, id_=1.2e-3, length=0.15, precurvature=cj.Arc(5.0, start=0.1)),
        ]
    )
    robots = [make(10.0), make(18.0)]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *robots)
    rotation, translation = jnp.array([0.0, 2.0]), jnp.array([-0.06, -0.03])
    # Traced robots cannot choose their step count, so fix it for the comparison.
    integrator = cj.FixedSteps(steps=8)
    batch = jax.vmap(
        lambda r: cj.solve(r, rotation, translation, integrator=integrator, throw=False)
    )(stacked)
    for k, robot in enumerate(robots):
        one = cj.solve(robot, rotation, translation, integrator=integrator)
        assert_close("tip_position", batch.tip_position[k], one.tip_position, atol=1e-12)


def test_warm_start_from_a_previous_solution(test_robot):
    rotation = jnp.array([0.4, -1.3, 2.0])
    translation = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    first = cj.solve(test_robot, rotation, translation)
    again = cj.solve(test_robot, rotation + 1e-3, translation, initial_guess=first)
    cold = cj.solve(test_robot, rotation + 1e-3, translation)
    assert int(again.num_steps) <= int(cold.num_steps)
    assert int(again.num_steps) <= 3
    assert_close("tip_position", again.tip_position, cold.tip_position, atol=1e-10)


def _tip_x(robot, curvature, length):
    robot = eqx.tree_at(lambda r: r.tubes[0].precurvature.curvatures, robot, curvature[None])
    robot = eqx.tree_at(lambda r: r.tubes[0].length, robot, length)
    rotation = jnp.array([0.4, -1.3, 2.0])
    sol = cj.solve(robot, rotation, jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION))
    return sol.tip_position[0]


@pytest.mark.slow  # duplicated by a faster test; run with -m slow
def test_gradient_with_respect_to_design_matches_finite_differences(test_robot):
    k0, l0 = jnp.asarray(25.0), jnp.asarray(0.25)
    grad_k, grad_l = jax.grad(_tip_x, argnums=(1, 2))(test_robot, k0, l0)
    hk, hl = 1e-4, 1e-6
    fd_k = (_tip_x(test_robot, k0 + hk, l0) - _tip_x(test_robot, k0 - hk, l0)) / (2 * hk)
    fd_l = (_tip_x(test_robot, k0, l0 + hl) - _tip_x(test_robot, k0, l0 - hl)) / (2 * hl)
    np.testing.assert_allclose(grad_k, fd_k, rtol=1e-5)
    np.testing.assert_allclose(grad_l, fd_l, rtol=1e-5)
    assert abs(float(grad_k)) > 0 and abs(float(grad_l)) > 0


def _planar_tip(theta, length):
    """Tip of a planar curve bending towards -y with tangent angle theta(sigma)."""
    quad = pytest.importorskip("scipy.integrate").quad
    y = -quad(lambda s: np.sin(theta(s)), 0.0, length, limit=200)[0]
    z = quad(lambda s: np.cos(theta(s)), 0.0, length, limit=200)[0]
    return np.array([0.0, y, z])


class Clothoid(cj.AbstractSmoothPrecurvature):
    rate: jax.Array
    jumps: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(0))

    def __call__(self, sigma):
        return self.rate * sigma, jnp.zeros_like(sigma)


@pytest.mark.slow  # ~20 s; smooth precurvatures: test_identities and the helix cases
def test_user_defined_smooth_precurvature():
    robot = cj.Robot([tube(length=0.12, precurvature=Clothoid(rate=jnp.asarray(150.0)))])
    sol = cj.solve(robot, jnp.array([0.0]))
    expected = _planar_tip(lambda s: 75.0 * s**2, 0.12)
    assert_close("tip_position", sol.tip_position, expected, atol=1e-7)


def test_piecewise_precurvature():
    starts, kappas = [0.02, 0.06, 0.09], [10.0, 0.0, -20.0]
    robot = cj.Robot([tube(length=0.12, precurvature=cj.Piecewise(starts, kappas))])
    sol = cj.solve(robot, jnp.array([0.0]))

    ends = starts[1:] + [np.inf]

    def theta(s):
        return sum(k * max(min(s, e) - a, 0.0) for a, e, k in zip(starts, ends, kappas))

    assert_close("tip_position", sol.tip_position, _planar_tip(theta, 0.12), atol=1e-7)


def test_helix_before_the_constraint_point_adds_its_built_in_twist():
    # A helical part held straight behind s = 0 still turns the material frame by the
    # integral of its torsion: psi(0) = alpha + tau * (held helical length).
    robot = cj.Robot([tube(length=0.2, precurvature=cj.Helix(8.0, 6.0, start=0.05))])
    sol = cj.solve(robot, jnp.array([0.3]), jnp.array([-0.08]))
    assert_close("base_twist", sol.base_twist, [0.3 + 6.0 * 0.03], atol=1e-12)
    assert_close("base_torque", sol.base_torque, [0.0], atol=1e-12)


@pytest.mark.slow  # ~15 s; float32 is measured by the benchmarks
def test_float32_gives_the_same_shape_roughly():
    with jax.enable_x64(False):
        robot = cj.examples.paper_robot()
        sol = cj.solve(robot, jnp.asarray(cj.examples.PAPER_FIG3_ROTATION, jnp.float32))
        assert sol.tip_position.dtype == jnp.float32
        tip = np.asarray(sol.tip_position)
    np.testing.assert_allclose(tip * 1e3, [31.897, -41.713, 76.601], atol=1e-2)


@pytest.mark.slow  # duplicated by a faster test; run with -m slow
def test_derivatives_in_rotation_and_translation_match_finite_differences(test_robot):
    # The cut points move with beta, so the tip is differentiable in the translations;
    # forward and reverse mode agree (implicit differentiation of the Newton root).
    rotation = jnp.array([0.4, -1.3, 2.0])
    translation = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    tip = lambda a, b: cj.solve(test_robot, a, b).tip_position
    Ja_fwd, Jb_fwd = jax.jacfwd(tip, argnums=(0, 1))(rotation, translation)
    Ja_rev = jax.jacrev(tip)(rotation, translation)
    np.testing.assert_allclose(Ja_rev, Ja_fwd, atol=1e-12)
    h = 1e-6
    for J, x, which in ((Ja_fwd, rotation, 0), (Jb_fwd, translation, 1)):
        for i in range(3):
            plus = [rotation, translation]
            minus = [rotation, translation]
            plus[which] = x.at[i].add(h)
            minus[which] = x.at[i].add(-h)
            fd = (tip(*plus) - tip(*minus)) / (2 * h)
            np.testing.assert_allclose(J[:, i], fd, rtol=1e-6, atol=1e-9)


def test_float32_converges_where_a_first_small_step_is_not_yet_the_root():
    # In float32 the tolerance is 1e-4 1/m, so "1e4 tolerances" alone once accepted a first
    # Newton step of 1 1/m as converged (29 % of the paper robot's random rotations came
    # back as residual_too_large). The tip must match float64's within the library's 1 um.
    rotations = [[0.86055566, -1.44647274, -2.88414841], [0.3, -1.0, 2.0], [2.5, 0.4, -1.2]]
    robot = cj.examples.paper_robot()
    with jax.enable_x64(False):
        robot32 = cj.examples.paper_robot()
        sols32 = [cj.solve(robot32, jnp.asarray(a, jnp.float32), throw=False) for a in rotations]
        assert all(bool(s.converged) for s in sols32)
        tips32 = np.stack([np.asarray(s.tip_position, np.float64) for s in sols32])
    tips64 = np.stack([np.asarray(cj.solve(robot, jnp.asarray(a)).tip_position) for a in rotations])
    assert_close("tip_position float32 vs float64", tips32, tips64, atol=1e-6)
