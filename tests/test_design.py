"""Design optimisation with optax: precurvatures so that the tip reaches targets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tube

import cannula_jax as cj

optax = pytest.importorskip("optax")

TRUE_CURVATURES = np.array([12.0, 6.0])  # 1/m; the targets are this design's tips
ROTATIONS = jnp.array([[0.0, np.pi / 2], [1.0, -1.0], [2.0, 0.5]])
TRANSLATIONS = jnp.array([[-0.06, -0.03], [-0.04, -0.02], [-0.08, -0.05]])


def _robot(curvatures):
    return cj.Robot(
        [
            tube(
                od=1.0e-3, id_=0.8e-3, E=60e9, length=0.20, precurvature=cj.Arc(curvatures[0], 0.12)
            ),
            tube(
                od=1.4e-3, id_=1.2e-3, E=60e9, length=0.15, precurvature=cj.Arc(curvatures[1], 0.10)
            ),
        ]
    )


def _tips(robot):
    sols = jax.vmap(lambda a, b: cj.solve(robot, a, b, throw=False, branch="nearest"))(
        ROTATIONS, TRANSLATIONS
    )
    return sols


def _loss(log_curvature, targets):
    sols = _tips(_robot(jnp.exp(log_curvature)))  # exp keeps the curvatures positive
    error_mm2 = jnp.sum((sols.tip_position - targets) ** 2, axis=-1) * 1e6
    # Keep every equilibrium away from a fold (stability margin > 0.2).
    penalty = jnp.sum(jax.nn.relu(0.2 - sols.stability_margin) ** 2)
    return jnp.mean(error_mm2) + 100.0 * penalty, sols


@pytest.mark.slow  # ~70 s; design gradients vs central differences: test_jacobian
def test_optax_design_reaches_the_targets_and_the_result_reproduces_from_scratch():
    targets = jnp.stack(
        [
            cj.solve(_robot(jnp.asarray(TRUE_CURVATURES)), a, b).tip_position
            for a, b in zip(ROTATIONS, TRANSLATIONS)
        ]
    )
    steps = 150
    optimiser = optax.adam(optax.cosine_decay_schedule(0.1, steps))
    log_curvature = jnp.log(jnp.array([3.0, 1.5]))  # a nearly straight start
    state = optimiser.init(log_curvature)

    @jax.jit
    def step(x, state):
        (loss, sols), grad = jax.value_and_grad(_loss, has_aux=True)(x, targets)
        updates, state = optimiser.update(grad, state)
        return optax.apply_updates(x, updates), state, loss, sols.converged

    losses = []
    for _ in range(steps):
        log_curvature, state, loss, converged = step(log_curvature, state)
        assert bool(jnp.all(converged))
        losses.append(float(loss))
    print(f"design loss {losses[0]:.3g} -> {losses[-1]:.3g} mm^2")
    assert losses[-1] < 1e-4 * losses[0] and losses[-1] < 1e-2
    curvatures = np.exp(np.asarray(log_curvature))
    # Three 3-D targets pin down two curvatures: the design that made them is recovered.
    np.testing.assert_allclose(curvatures, TRUE_CURVATURES, rtol=1e-2)
    # Verify from scratch: a fresh robot, solve() with its defaults (stable-branch search).
    robot = _robot(jnp.asarray(curvatures))
    for k in range(len(ROTATIONS)):
        sol = cj.solve(robot, ROTATIONS[k], TRANSLATIONS[k])
        assert bool(sol.stable)
        assert np.linalg.norm(np.asarray(sol.tip_position - targets[k])) < 2e-4
