r"""All equilibria at one actuation: a batched multi-start over the shooting unknowns.

Past the snapping threshold the boundary value problem has several solutions for the
same actuation (for two tubes: the planar one and a mirror pair). They differ in how far
each tube has wound up at the tip, so the starts are the torsionally rigid first-order
guesses of `_shooting` evaluated at base rotations with the outer tubes shifted around the
circle (a grid over the relative angles; rotating all tubes together is a symmetry), each
also scaled up (torsionally compliant tubes wind up by more than the rigid estimate). Newton
runs from every start at once under `vmap`; converged roots are deduplicated on the base
twist rates and sorted by elastic energy.
"""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from ._custom_types import ArrayLike
from ._integrator import AbstractIntegrator, FixedSteps
from ._robot import Robot
from ._shooting import rigid_guess, stacked_sections
from ._solution import Solution
from ._solve import _default_tolerance, _solve, check_actuation


def start_shifts(num_tubes: int, per_tube: int) -> np.ndarray:
    """Base-rotation shifts of the multi-start: a grid over tubes 2..n's relative angles."""
    angles = np.linspace(-np.pi, np.pi, per_tube, endpoint=False)
    rows = [
        np.concatenate([[0.0], combo]) for combo in itertools.product(angles, repeat=num_tubes - 1)
    ]
    return np.asarray(rows).reshape(-1, num_tubes)


def _starts_per_tube(num_tubes: int, given: int | None) -> int:
    """The default start grid: 12 shifts for two tubes, 8 per outer tube for three, 4 beyond."""
    return int({1: 1, 2: 12, 3: 8}.get(num_tubes, 4) if given is None else given)


@eqx.filter_jit
def _multistart(robot, rotation, translation, shifts, scales, integrator, rtol, atol, max_steps):
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    secs = stacked_sections(robot, translation)
    guesses = jax.vmap(lambda d: rigid_guess(robot, rotation + d, translation, integrator, secs))(
        jnp.asarray(shifts, dtype)
    )
    guesses = (jnp.asarray(scales, dtype)[:, None, None] * guesses[None]).reshape(
        -1, robot.num_tubes
    )
    solve_from = lambda g: _solve(  # noqa: E731
        robot, rotation, translation, g, integrator, rtol, atol, max_steps, "nearest"
    )
    return jax.vmap(solve_from)(guesses)


@eqx.filter_jit
def _multistart_grid(robot, rotations, translations, *static):
    return jax.vmap(lambda a, b: _multistart(robot, a, b, *static))(rotations, translations)


def equilibria(
    robot: Robot,
    rotation: ArrayLike,
    translation: ArrayLike | None = None,
    *,
    starts_per_tube: int | None = None,
    scales: tuple[float, ...] = (1.0, 1.6),
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 60,
    distinct: float = 1e-6,
) -> Solution:
    r"""Every distinct equilibrium found at one actuation, sorted by elastic energy.

    **Arguments:**

    - `robot`, `rotation`, `translation`: as for [`solve`][].
    - `starts_per_tube`: shifts per outer tube of the start grid (default 12 for two
      tubes, 8 for three, 4 beyond), so there are `starts_per_tube ** (n - 1) *
      len(scales)` Newton solves, batched.
    - `scales`: factors applied to each rigid guess.
    - `integrator`, `rtol`, `atol`, `max_steps`: as for [`solve`][].
    - `distinct`: two roots are the same equilibrium when their base twist rates differ
      by less than `distinct * (1 + max |zeta|)` (1/m).

    **Returns:** a [`Solution`][] whose fields have a leading axis of length $k \ge 0$,
    the number of distinct converged equilibria, lowest energy first; read `stable` and
    `stability_margin` for each. Index it with `jax.tree.map(lambda x: x[i], sols)`.

    This is a search, not a proof: an equilibrium whose basin no start reaches is missed.
    Not jittable itself (the number found is data-dependent); its batched Newton solves
    are jitted once per robot structure.
    """
    rotation, translation = check_actuation("equilibria", robot, rotation, translation)
    n = robot.num_tubes
    shifts = start_shifts(n, _starts_per_tube(n, starts_per_tube))
    if isinstance(integrator, FixedSteps):
        integrator = integrator.for_robot(robot)
    dtype = jnp.result_type(float)
    rtol = _default_tolerance(dtype) if rtol is None else float(rtol)
    atol = _default_tolerance(dtype) if atol is None else float(atol)
    batch = _multistart(
        robot,
        rotation,
        translation,
        shifts,
        np.asarray(scales, dtype=float),
        integrator,
        rtol,
        atol,
        int(max_steps),
    )
    index = _distinct(
        np.asarray(batch.base_twist_rate),
        np.asarray(batch.converged),
        np.asarray(batch.energy),
        distinct,
    )
    return jtu.tree_map(lambda x: x[index], batch)


def _distinct(zeta, converged, energy, distinct):
    """Indices of the distinct converged roots, lowest energy first."""
    order = [i for i in np.argsort(np.where(converged, energy, np.inf)) if converged[i]]
    scale = 1.0 + (np.max(np.abs(zeta[converged])) if converged.any() else 0.0)
    kept: list[int] = []
    for i in order:
        if all(np.max(np.abs(zeta[i] - zeta[j])) > distinct * scale for j in kept):
            kept.append(i)
    return np.asarray(kept, dtype=int)


class SnapCheck(eqx.Module):
    """The result of [`snap_free`][].

    **Attributes:**

    - `snap_free`: bool, no unstable equilibrium was found anywhere on the grid.
    - `worst_margin`: the smallest `stability_margin` of any equilibrium found (<= 0 iff
      the design snaps somewhere on the grid).
    - `worst_rotation`, `worst_translation`: `(n,)` the actuation where it was found.
    - `rotations`, `translations`: `(g, n)` the actuations checked.
    - `num_equilibria`: `(g,)` distinct equilibria found at each.
    """

    snap_free: bool = eqx.field(static=True)
    worst_margin: float = eqx.field(static=True)
    worst_rotation: np.ndarray
    worst_translation: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    num_equilibria: np.ndarray


def snap_free(
    robot: Robot,
    translations: ArrayLike | None = None,
    *,
    rotations_per_tube: int = 8,
    starts_per_tube: int | None = None,
    scales: tuple[float, ...] = (1.0, 1.6),
    integrator: AbstractIntegrator = FixedSteps(),
    max_steps: int = 60,
    distinct: float = 1e-6,
) -> SnapCheck:
    r"""The design test: can this robot snap anywhere in its actuation range?

    A robot snaps iff some actuation has an unstable equilibrium: equilibria then come in
    several branches joined at folds, and rotating through a fold makes the robot jump.
    If every equilibrium everywhere is a non-degenerate minimum, the degree argument
    ($\sum (-1)^{\text{index}} = 1$) leaves exactly one, and it never snaps. This test
    samples the relative base rotations of tubes 2..n on a grid of `rotations_per_tube`
    angles each (the worst case of two tubes, a relative rotation of $\pi$, is on it), at
    every row of `translations` (`(m, n)`, default: all zero), runs [`equilibria`][] at
    each, and reports the worst stability margin. Use [`two_tube_snap_free`][] for the
    closed form of two fully overlapping tubes; use the `stability_margin` of chosen
    actuations as a differentiable penalty in design optimisation.

    A sampled check, not a proof: a snapping region smaller than the grid can be missed.
    """
    n = robot.num_tubes
    if translations is None:
        translations = np.zeros((1, n))
    translations = np.atleast_2d(np.asarray(translations, dtype=float))
    if translations.shape[1] != n:
        raise ValueError(
            f"snap_free: `translations` must have shape (m, {n}); got {translations.shape}."
        )
    grid = start_shifts(n, int(rotations_per_tube))
    rotations = np.concatenate([grid] * translations.shape[0])
    trans = np.repeat(translations, grid.shape[0], axis=0)
    for j in range(rotations.shape[0]):
        check_actuation("snap_free", robot, rotations[j], trans[j])
    shifts = start_shifts(n, _starts_per_tube(n, starts_per_tube))
    if isinstance(integrator, FixedSteps):
        integrator = integrator.for_robot(robot)
    dtype = jnp.result_type(float)
    tol = _default_tolerance(dtype)
    batch = _multistart_grid(
        robot,
        jnp.asarray(rotations, dtype),
        jnp.asarray(trans, dtype),
        shifts,
        np.asarray(scales, dtype=float),
        integrator,
        tol,
        tol,
        int(max_steps),
    )
    converged = np.asarray(batch.converged)
    zeta = np.asarray(batch.base_twist_rate)
    energy = np.asarray(batch.energy)
    margin = np.asarray(batch.stability_margin)
    counts, worst, where = [], np.inf, 0
    for j in range(rotations.shape[0]):
        kept = _distinct(zeta[j], converged[j], energy[j], distinct)
        counts.append(len(kept))
        if len(kept) and np.min(margin[j, kept]) < worst:
            worst, where = float(np.min(margin[j, kept])), j
    return SnapCheck(
        snap_free=bool(worst > 0),
        worst_margin=float(worst),
        worst_rotation=rotations[where],
        worst_translation=trans[where],
        rotations=rotations,
        translations=trans,
        num_equilibria=np.asarray(counts),
    )
