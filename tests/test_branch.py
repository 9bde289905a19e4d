"""Right answers on real robots: the branch from scratch, flush tips, one discretisation,
out-of-range parameters inside jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close, tube, two_tube_near_threshold

import cannula_jax as cj


def _random_actuations(robot, count, seed):
    rotation, translation = cj.sample_actuations(robot, count, seed=seed, method="uniform")
    return np.asarray(rotation), np.asarray(translation)


@pytest.mark.parametrize("which", ["test_robot", "two_tube"])
def test_default_is_the_lowest_energy_stable_equilibrium(which, test_robot):
    # Against the multistart: wherever it finds several stable equilibria, the default
    # answer from scratch is the one of lowest potential energy.
    if which == "test_robot":
        robot = test_robot
        rotation, translation = _random_actuations(robot, 24, seed=11)
    else:
        robot, beta, _ = two_tube_near_threshold(1.4, transmission=0.05)
        rng = np.random.default_rng(4)
        rotation = np.stack([np.zeros(24), rng.uniform(0.5 * np.pi, 1.5 * np.pi, 24)], axis=1)
        translation = np.tile(np.asarray(beta), (24, 1))
    found = cj.equilibria_batch(robot, rotation, translation)
    default = cj.solve_batch(robot, rotation, translation)
    multi = np.asarray(found.num_stable) >= 2
    assert multi.sum() >= 3, "the sample should contain multistable configurations"
    for j in np.flatnonzero(multi):
        lowest = int(found.lowest_stable[j])
        assert bool(default.stable[j])
        assert_close(
            f"tip of configuration {j}",
            default.tip_position[j],
            found.tip_position[j, lowest],
            atol=1e-7,
        )
    # The flag reports what the search saw: never multistable where the multistart finds
    # a single stable equilibrium.
    unique = np.asarray(found.num_stable) == 1
    assert not np.any(np.asarray(default.multistable)[unique])


def test_flush_tips_from_lengths_that_round_differently():
    # Tips at 0.25 - 0.2 and 0.08 - 0.03 m: 0.04999999999999999 and 0.05.
    tips = (0.25 - 0.2, 0.08 - 0.03)
    assert tips[0] < tips[1]
    robot = cj.Robot(
        [
            tube(0.9e-3, 0.7e-3, 60e9, 0.33, 0.25, cj.Arc(curvature=10.0, start=0.19)),
            tube(1.3e-3, 1.1e-3, 60e9, 0.33, 0.08, cj.Arc(curvature=6.0, start=0.04)),
        ]
    )
    rotation = jnp.array([0.3, 1.1])
    rounded = cj.solve(robot, rotation, jnp.array([-0.2, -0.03]))
    assert bool(rounded.converged)
    # The same robot with the tips exactly flush (0.05 m both).
    exact = cj.solve(robot, rotation, jnp.array([-0.2, -0.03 - (tips[1] - tips[0])]))
    assert_close("tip", rounded.tip_position, exact.tip_position, atol=1e-12)
    # One cut, not two: no section of the length of the rounding.
    from cannula_jax._robot import sections

    cut = sections(robot, jnp.array([-0.2, -0.03]))
    lengths = np.asarray(cut.upper - cut.lower)
    assert np.all((lengths == 0) | (lengths > 1e-6))
    # A tip really behind the next outer one is still refused, printed so that the two
    # numbers differ.
    with pytest.raises(ValueError, match=r"s = 0\.0\d* m\) must be at or beyond") as info:
        cj.solve(robot, rotation, jnp.array([-0.2001, -0.03]))
    message = str(info.value)
    first, second = (part.split(" m")[0] for part in message.split("s = ")[1:3])
    assert first != second


def test_same_steps_traced_and_concrete():
    # A strongly curved robot, whose step rule gives more than the minimum: inside jit over
    # the robot the discretisation is the same as outside, so the tips agree to round-off.
    robot = cj.Robot(
        [
            tube(0.9e-3, 0.7e-3, 60e9, 0.33, 0.25, cj.Arc(curvature=25.0, start=0.05)),
            tube(1.3e-3, 1.1e-3, 60e9, 0.33, 0.12, cj.Arc(curvature=6.0, start=0.09)),
        ]
    )
    integrator = cj.FixedSteps()
    concrete = int(integrator.substeps(robot))
    traced = int(jax.jit(integrator.substeps)(robot))
    assert concrete == traced > 1
    rotation, translation = jnp.array([0.2, 1.0]), jnp.array([-0.1, -0.05])
    direct = cj.solve(robot, rotation, translation, branch="nearest").tip_position
    jitted = jax.jit(
        lambda r: cj.solve(r, rotation, translation, branch="nearest", throw=False).tip_position
    )(robot)
    assert_close("tip", jitted, direct, atol=1e-13)


def test_out_of_range_parameter_inside_jit_is_flagged():
    def build(nu):
        return cj.Robot(
            [
                cj.Tube(1e-3, 0.8e-3, 60e9, 0.2, cj.Arc(10.0), poisson_ratio=nu),
                cj.Tube(1.4e-3, 1.2e-3, 60e9, 0.1, cj.Arc(5.0), poisson_ratio=0.3),
            ]
        )

    with pytest.raises(ValueError, match="poisson_ratio"):
        build(19.0)

    @jax.jit
    def tip(nu):
        sol = cj.solve(build(nu), jnp.array([0.0, 1.0]), jnp.array([-0.1, 0.0]), throw=False)
        return sol.tip_position, sol.result._value

    good, result = tip(0.33)
    assert int(result) == int(cj.RESULTS.successful._value)
    bad, result = tip(19.0)
    assert int(result) == int(cj.RESULTS.invalid_parameters._value)
    assert np.all(np.isnan(np.asarray(bad)))


def test_the_start_search_picks_in_stable_argsort_order():
    from cannula_jax._guess import smallest

    rng = np.random.default_rng(3)
    values = np.round(rng.normal(size=40), 1)  # many ties
    values[[3, 17, 29]] = np.inf  # not local minima
    values[[8]] = np.nan
    picked = jax.jit(lambda v: smallest(v, 12))(jnp.asarray(values))
    expected = np.argsort(np.where(np.isnan(values), np.inf, values), kind="stable")[:12]
    np.testing.assert_array_equal(np.asarray(picked), expected)
    # More picks than finite entries: the rest in index order, none twice.
    few = np.full(6, np.inf)
    few[4] = 1.0
    np.testing.assert_array_equal(np.asarray(smallest(jnp.asarray(few), 6)), [4, 0, 1, 2, 3, 5])


def test_the_block_pick_and_the_rank_order_are_a_stable_argsort():
    from cannula_jax._guess import grid_minima, stable_order

    rng = np.random.default_rng(4)
    values = np.round(rng.normal(size=(6, 40)), 1)  # ties
    values[rng.random(values.shape) < 0.8] = np.inf  # most points are not minima
    values[0, 5] = np.nan
    values[1, :] = np.inf  # no minimum at all
    values[2, :30] = np.round(rng.normal(size=30), 1)  # more minima than the gathering takes
    stable = np.argsort(np.where(np.isnan(values), np.inf, values), axis=1, kind="stable")
    np.testing.assert_array_equal(np.asarray(stable_order(jnp.asarray(values))), stable)
    for rows in (values, values[3:]):  # with a row of 30 minima, and without
        pick, real = jax.jit(lambda v: grid_minima(v, 8))(jnp.asarray(rows))
        pick, real = np.asarray(pick), np.asarray(real)
        expected = np.argsort(np.where(np.isnan(rows), np.inf, rows), axis=1, kind="stable")
        finite = np.isfinite(rows).sum(axis=1)
        np.testing.assert_array_equal(real, np.arange(8)[None, :] < finite[:, None])
        # The real picks are those of the stable argsort; the fillers are never real.
        np.testing.assert_array_equal(np.where(real, pick, -1), np.where(real, expected[:, :8], -1))
    # The argmin branch (a row over the gathering's 16 slots), then the gathering branch,
    # with rows of more than the 8 picks.
    assert (np.isfinite(values).sum(axis=1) > 16).any()
    finite = np.isfinite(values[3:]).sum(axis=1)
    assert (finite <= 16).all() and (finite > 8).any()


def test_computed_once_is_the_function_under_jit_vmap_and_jvp():
    from cannula_jax._compile import computed_once

    x = jnp.linspace(0.1, 2.0, 7)
    sin = 2.0 * np.sin(np.asarray(x))
    f = lambda v: computed_once(jnp.sin, v) * 2.0  # noqa: E731
    assert_close("jit", jax.jit(f)(x), sin, atol=1e-15)
    assert_close("vmap", jax.vmap(f)(x[:, None])[:, 0], sin, atol=1e-15)
    _, tangent = jax.jvp(f, (x,), (jnp.ones_like(x),))
    assert_close("jvp", tangent, 2.0 * np.cos(np.asarray(x)), atol=1e-15)
    _, tangent = jax.jvp(jax.vmap(f), (x[:, None],), (jnp.ones_like(x)[:, None],))
    assert_close("jvp of vmap", tangent[:, 0], 2.0 * np.cos(np.asarray(x)), atol=1e-15)
    # A batched value closed over, and a batched integer one, reach the branch too.
    scale, shift = jnp.arange(7.0), jnp.arange(7)
    g = jax.vmap(lambda v, a, k: computed_once(lambda u: jnp.sin(u) * a + k, v))
    want = np.sin(np.asarray(x)) * np.arange(7.0) + np.arange(7)
    assert_close("closure", jax.jit(g)(x, scale, shift), want, atol=1e-15)
    # Under vmap one branch serves every lane: a NaN lane stays its own (the predicate is
    # true for every bit pattern, not a test of the values).
    lanes = jax.vmap(f)(x.at[0].set(jnp.nan)[:, None])[:, 0]
    assert np.isnan(lanes[0]) and np.allclose(lanes[1:], sin[1:], atol=1e-15)
    # ... and no select between the branches (what a batched predicate would give).
    text = jax.jit(jax.vmap(f)).lower(x[:, None]).compile().as_text()
    assert "conditional" in text and " select(" not in text
    # A pytree goes through as a whole, leaves and structure unchanged.
    tree = {"a": x, "b": (2.0 * x[:3], jnp.float64(3.0))}
    out = jax.jit(lambda t: computed_once(lambda u: u, t))(tree)
    assert jax.tree.structure(out) == jax.tree.structure(tree)
    for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(tree)):
        assert_close("tree leaf", got, want, atol=0.0)


def test_one_kernel_is_the_function_tagged_only_where_unbatched():
    from cannula_jax._compile import _one_kernel_possible, one_kernel

    # A loop with a closed-over array and an integer count, doubling n times: x 2^n.
    x, scale = jnp.linspace(0.1, 2.0, 7), jnp.arange(7.0)

    def doubled(v, n):
        return jax.lax.fori_loop(0, n, lambda i, u: (2.0 + 0.0 * jnp.sum(scale)) * u, v), n + 1

    f = lambda v, n: one_kernel(doubled, v, n)  # noqa: E731
    (got, count) = jax.jit(f)(x, jnp.int32(5))
    assert_close("jit", got, 32.0 * np.asarray(x), atol=0.0)
    assert int(count) == 6 and count.dtype == jnp.int32  # integers round-trip exactly
    big = jnp.int32(2**31 - 2)  # beyond a float32's integers, and a float64's rounding
    assert int(jax.jit(lambda k: one_kernel(lambda j: j + 1, k))(big)) == 2**31 - 1
    lanes = jax.vmap(f)(x[:, None], jnp.arange(7, dtype=jnp.int32))[0][:, 0]
    assert_close("vmap", lanes, np.asarray(x) * 2.0 ** np.arange(7), atol=0.0)
    # Both modes of autodiff go through (those of the function as it is): d(sum 32 sin x)/dx.
    five = lambda u: jax.lax.fori_loop(0, 5, lambda i, w: 2.0 * w, u)  # noqa: E731
    wavy = lambda v: jnp.sum(one_kernel(five, jnp.sin(v)))  # noqa: E731
    assert_close("grad", jax.grad(wavy)(x), 32.0 * np.cos(np.asarray(x)), atol=1e-13)
    _, tangent = jax.jvp(wavy, (x,), (jnp.ones_like(x),))
    assert_close("jvp", tangent, 32.0 * np.sum(np.cos(np.asarray(x))), atol=1e-12)
    # Tagged as one kernel (a call XLA must not inline) where it can be, never under vmap,
    # and not where the computation holds what the kernel emitter cannot (a sort).
    tag = 'inlineable="false"'
    one = jax.jit(f).lower(x, jnp.int32(5)).compile().as_text()
    assert (tag in one) == _one_kernel_possible()
    batched = jax.jit(jax.vmap(f)).lower(x[:, None], jnp.arange(7, dtype=jnp.int32))
    assert tag not in batched.compile().as_text()
    sort = jax.jit(lambda v: one_kernel(jnp.sort, v)).lower(x).compile().as_text()
    assert tag not in sort


ONE_KERNEL_SCRIPT = """
import json, os, sys
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import cannula_jax as cj
robot = cj.examples.three_tube_test_robot()
a, b = jnp.array([0.3, -1.0, 2.0]), jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
sol = cj.solve(robot, a, b)
text = jax.jit(lambda a: cj.solve(robot, a, b, throw=False).tip_position).lower(a).as_text()
print(json.dumps(dict(tip=sol.tip_position.tolist(), margin=float(sol.stability_margin),
    error=float(sol.error_estimate), steps=int(sol.num_steps),
    jacobian=cj.tip_jacobian(robot, a, b).tolist(), tagged="xla_cpu_small_call" in text)))
"""


def test_one_kernel_programs_give_the_equilibrium_of_the_kernel_per_fusion_ones(test_robot):
    # The same solve, tip Jacobian and error estimate in a process with the one kernels
    # turned off (CANNULA_JAX_ONE_KERNEL=0): the same numbers to round-off.
    import json
    import os
    import pathlib
    import subprocess
    import sys

    from cannula_jax._compile import _one_kernel_possible

    env = dict(os.environ, CANNULA_JAX_ONE_KERNEL="0")
    done = subprocess.run(
        [sys.executable, "-c", ONE_KERNEL_SCRIPT],
        check=True,
        cwd=pathlib.Path(__file__).parent.parent,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    child = json.loads(done.stdout.strip().splitlines()[-1])
    assert child["tagged"] is False
    a, b = jnp.array([0.3, -1.0, 2.0]), jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    sol = cj.solve(test_robot, a, b)
    text = jax.jit(lambda a: cj.solve(test_robot, a, b, throw=False).tip_position).lower(a)
    assert ("xla_cpu_small_call" in text.as_text()) == _one_kernel_possible()
    assert_close("tip", np.asarray(child["tip"]), sol.tip_position, atol=1e-15)
    assert_close("margin", child["margin"], sol.stability_margin, atol=0.0, rtol=1e-10)
    assert_close("error estimate", child["error"], sol.error_estimate, atol=0.0, rtol=1e-8)
    assert child["steps"] == int(sol.num_steps)
    jacobian = cj.tip_jacobian(test_robot, a, b)
    assert_close("jacobian", np.asarray(child["jacobian"]), jacobian, atol=1e-12)


def test_grid_energies_from_tables_equal_the_energy_point_by_point():
    # E_b on the start search's grid comes from n cosines and a product with constant
    # tables (angle addition); the definition, the pairwise sum of
    # P cos(phi_i - phi_j) - Q sin(phi_i - phi_j), evaluated here in NumPy point by point.
    from cannula_jax._guess import grid_bending_energy, relative_grid

    rng = np.random.default_rng(5)
    for n, per in ((2, 32), (3, 12), (4, 8)):
        P = rng.normal(size=(n, n))
        P = P + P.T
        Q = rng.normal(size=(n, n))
        Q = Q - Q.T
        phi0 = rng.uniform(-np.pi, np.pi, n)
        relative = relative_grid(n, per)
        shift = rng.normal(size=(relative.shape[0], 1))  # a common rotation changes nothing
        phi = phi0[None, :] + relative + shift
        diff = phi[:, :, None] - phi[:, None, :]
        off = 1.0 - np.eye(n)  # pairs i != j
        expected = -0.5 * np.sum(off * (P * np.cos(diff) - Q * np.sin(diff)), axis=(1, 2))
        actual = grid_bending_energy(jnp.asarray(P), jnp.asarray(Q), jnp.asarray(phi0), relative)
        assert_close(f"grid energy, {n} tubes", actual, expected, atol=1e-12)


def test_library_jit_partitions_like_filter_jit_and_traces_once_per_signature():
    # The library's top-level dispatch (`_compile.jit`): arrays traced, every other leaf
    # static, non-array outputs returned as they are, one trace per signature.
    from cannula_jax._compile import jit

    traces = []

    def f(x, scale, *, name, extra=None):
        traces.append(name)
        return {"y": x * scale, "name": name, "none": extra, "n": x.shape[0]}

    g = jit(f)
    x = jnp.arange(3.0)
    out = g(x, 2.0, name="a")
    assert out["name"] == "a" and out["none"] is None and out["n"] == 3
    assert out["y"].is_ready()  # it returns once the program has run, as filter_jit does
    np.testing.assert_array_equal(out["y"], 2.0 * np.arange(3.0))
    np.testing.assert_array_equal(g(x + 1.0, 2.0, name="a")["y"], 2.0 * (np.arange(3.0) + 1.0))
    assert traces == ["a"]  # the same structure, static leaves and shapes: no new trace
    np.testing.assert_array_equal(g(x, 3.0, name="a")["y"], 3.0 * np.arange(3.0))
    assert len(traces) == 2  # a new static leaf is a new program
    # A new shape whose static output differs: from then on that function goes through
    # equinox's own partition, each call with its own output.
    assert g(jnp.arange(5.0), 2.0, name="a")["n"] == 5
    assert g(x, 2.0, name="a")["n"] == 3
    # Under a caller's transformation it is the caller's program.
    inner = jax.jit(lambda v: g(v, 2.0, name="b")["y"])(x)
    np.testing.assert_array_equal(inner, 2.0 * np.arange(3.0))
    batched = jax.vmap(lambda v: g(v, 2.0, name="c")["y"])(jnp.ones((2, 3)))
    np.testing.assert_array_equal(batched, 2.0 * np.ones((2, 3)))


def test_step_rule_and_lengths_kept_per_robot_object_follow_each_robot():
    # The per-call path keeps the step rule and the tube lengths per robot object; a robot
    # changed by `eqx.tree_at` is a new object and gets its own. The rule's closed form:
    # m = ceil(clip(ceil(2.5 Theta), 6, 66) / 6) with Theta the total bending angle.
    import equinox as eqx

    from cannula_jax._integrator import static_substeps
    from cannula_jax._robot import concrete_lengths

    mild = cj.Robot([tube(length=0.25, precurvature=cj.Arc(5.0))])  # Theta = 1.25 rad
    assert static_substeps(cj.FixedSteps(), mild) == 1
    assert static_substeps(cj.FixedSteps(), mild) == 1
    strong = eqx.tree_at(lambda r: r.tubes[0].precurvature.curvatures, mild, jnp.array([40.0]))
    assert static_substeps(cj.FixedSteps(), strong) == 5  # Theta = 10 rad: ceil(25 / 6)
    assert static_substeps(cj.FixedSteps(), mild) == 1
    longer = eqx.tree_at(lambda r: r.tubes[0].length, mild, jnp.asarray(0.3))
    assert concrete_lengths(mild).tolist() == [0.25]
    assert concrete_lengths(longer).tolist() == [0.3]
    assert concrete_lengths(mild).tolist() == [0.25]
