r"""All equilibria at one actuation (or many): a batched multi-start over the unknowns.

Past the snapping threshold the boundary value problem has several solutions for the
same actuation (for two tubes: the planar one and a mirror pair). They differ in how far
each tube has wound up at the tip, so the starts are the torsionally rigid first-order
guesses of `_guess` at base angles with the outer tubes shifted around the circle (a grid
over the relative angles; rotating all tubes together is a symmetry), each also scaled up
(torsionally compliant tubes wind up by more than the rigid estimate), plus every start of
[`solve`][]'s branch choice (so that the multistart sees at least what `solve` sees).
Newton runs from every start as its own element of [`solve_batch`][] (`branch="nearest"`,
on the lanes of the batched engine); converged roots are deduplicated on the unknowns and
sorted by potential energy.
"""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from ._compile import jit
from ._custom_types import Array, ArrayLike, Bool, Float, Int
from ._guess import actuator_angles, coefficients, rigid_guess, start_table
from ._integrator import AbstractIntegrator, FixedSteps, static_substeps
from ._loads import make_loads
from ._robot import Robot
from ._solution import Solution
from ._solve import PRIMARY_STARTS, _solve, check_actuation, default_tolerance, prepare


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


@jit
def _starts(robot, rotations, translations, loads, shifts, scales, integrator):
    """`(m, starts, unknowns)` guesses for `m` actuations."""

    def one(rotation, translation, load):
        _, _, rotation, field, secs = prepare(robot, rotation, translation, load)
        substeps = integrator.substeps(robot)
        P, Q = coefficients(field, secs, integrator, substeps)
        phi0 = actuator_angles(field, rotation)
        grid = rigid_guess(field, P, Q, phi0[None, :] + shifts)
        grid = (scales[:, None, None] * grid[None]).reshape(-1, field.n)
        if field.loaded:
            grid = jnp.concatenate([grid, jnp.zeros((grid.shape[0], 2), grid.dtype)], axis=1)
        table, _ = start_table(field, rotation, secs, integrator, substeps, PRIMARY_STARTS)
        return jnp.concatenate([table, grid])

    return jax.vmap(one)(rotations, translations, loads)


class Equilibria(eqx.Module):
    r"""What [`equilibria_batch`][] returns: every distinct equilibrium found at each of
    `m` actuations, lowest potential energy first, padded to `k` per actuation.

    **Attributes:** `count` `(m,)` how many were found; then `(m, k, ...)` arrays, NaN (or
    False) past `count`: `tip_position`, `tip_rotation`, `base_twist_rate`,
    `base_moment`, `energy`, `potential_energy`, `stable`, `stability_margin`; and
    `num_stable` `(m,)`, `lowest_stable` `(m,)` (the index of the stable one of lowest
    potential energy, -1 if none).
    """

    count: Int[Array, " m"]
    tip_position: Float[Array, "m k 3"]
    tip_rotation: Float[Array, "m k 3 3"]
    base_twist_rate: Float[Array, "m k tubes"]
    base_moment: Float[Array, "m k 3"]
    energy: Float[Array, "m k"]
    potential_energy: Float[Array, "m k"]
    stable: Bool[Array, "m k"]
    stability_margin: Float[Array, "m k"]
    num_stable: Int[Array, " m"]
    lowest_stable: Int[Array, " m"]


def _distinct(x, converged, energy, distinct):
    """Indices of the distinct converged roots, lowest energy first."""
    order = [i for i in np.argsort(np.where(converged, energy, np.inf)) if converged[i]]
    scale = 1.0 + (np.max(np.abs(x[converged])) if converged.any() else 0.0)
    kept: list[int] = []
    for i in order:
        if all(np.max(np.abs(x[i] - x[j])) > distinct * scale for j in kept):
            kept.append(i)
    return np.asarray(kept, dtype=int)


def _loads_kwargs(tip_force, tip_moment, gravity):
    return dict(tip_force=tip_force, tip_moment=tip_moment, gravity=gravity)


def _multistart(
    caller,
    robot,
    rotations,
    translations,
    loads_given,
    starts_per_tube,
    scales,
    integrator,
    rtol,
    atol,
    max_steps,
    distinct,
    progress,
    devices,
):
    """Flattened multistart through `solve_batch`; per actuation, the distinct roots."""
    from ._batched import _rows, solve_batch

    n = robot.num_tubes
    dtype = jnp.result_type(float)
    m = rotations.shape[0]
    load_rows = {k: _rows(caller, k, v, m, 3, dtype) for k, v in loads_given.items()}
    probe = {k: None if v is None else v[0] for k, v in load_rows.items()}
    loads = make_loads(caller, robot, **probe, dtype=dtype)
    batched_loads = None
    if loads is not None:
        batched_loads = type(loads)(
            **{k: None if v is None else jnp.asarray(v) for k, v in load_rows.items()}
        )
    shifts = jnp.asarray(start_shifts(n, _starts_per_tube(n, starts_per_tube)), dtype)
    table = _starts(
        robot,
        jnp.asarray(rotations, dtype),
        jnp.asarray(translations, dtype),
        batched_loads,
        shifts,
        jnp.asarray(scales, dtype),
        integrator,
    )
    S = table.shape[1]
    repeat = lambda a: None if a is None else np.repeat(np.asarray(a), S, axis=0)  # noqa: E731
    out = solve_batch(
        robot,
        repeat(rotations),
        repeat(translations),
        initial_guesses=np.asarray(table).reshape(m * S, -1),
        integrator=integrator,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        branch="nearest",
        progress=progress,
        progress_label=caller,
        devices=devices,
        **{k: repeat(v) for k, v in load_rows.items()},
    )
    out = jtu.tree_map(lambda v: np.asarray(v).reshape((m, S) + np.shape(v)[1:]), out)
    unknowns = np.concatenate(
        [out.base_twist_rate, out.base_moment[..., :2]]
        if loads is not None
        else [out.base_twist_rate],
        axis=-1,
    )
    groups = [
        _distinct(unknowns[j], out.converged[j], out.potential_energy[j], distinct)
        for j in range(m)
    ]
    return out, groups, loads is not None


def equilibria_batch(
    robot: Robot,
    rotations: ArrayLike,
    translations: ArrayLike | None = None,
    *,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    gravity: ArrayLike | None = None,
    starts_per_tube: int | None = None,
    scales: tuple[float, ...] = (1.0, 1.6),
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 60,
    distinct: float = 1e-6,
    max_equilibria: int = 8,
    progress: bool = False,
    devices=None,
) -> Equilibria:
    r"""[`equilibria`][] at many actuations at once: one batched multistart.

    **Arguments:** `rotations`, `translations`: `(m, n)` (or one `(n,)` translation);
    loads as in [`solve_batch`][]; the others as in [`equilibria`][];
    `max_equilibria`: the padded size `k` of the result (more are dropped, highest
    energy first).

    **Returns:** an [`Equilibria`][]. All starts of all actuations run as one
    [`solve_batch`][] (on its lanes, so nobody waits for the slowest start).
    """
    n = robot.num_tubes
    rotations = np.atleast_2d(np.asarray(rotations, dtype=float))
    m = rotations.shape[0]
    if translations is None:
        translations = np.zeros((m, n))
    translations = np.asarray(translations, dtype=float)
    if translations.shape == (n,):
        translations = np.broadcast_to(translations, (m, n))
    if rotations.shape[1:] != (n,) or translations.shape != (m, n):
        raise ValueError(
            f"equilibria_batch: `rotations` must have shape (m, {n}) and `translations` "
            f"(m, {n}) or ({n},); got {rotations.shape} and {translations.shape}."
        )
    for j in range(m):
        check_actuation("equilibria_batch", robot, rotations[j], translations[j])
    dtype = jnp.result_type(float)
    rtol = default_tolerance(dtype) if rtol is None else float(rtol)
    atol = default_tolerance(dtype) if atol is None else float(atol)
    out, groups, _ = _multistart(
        "equilibria_batch",
        robot,
        rotations,
        translations,
        _loads_kwargs(tip_force, tip_moment, gravity),
        starts_per_tube,
        scales,
        integrator,
        rtol,
        atol,
        int(max_steps),
        distinct,
        progress,
        devices,
    )
    k = int(max_equilibria)
    fields = dict(
        tip_position=(out.tip_position, np.nan),
        tip_rotation=(out.tip_rotation, np.nan),
        base_twist_rate=(out.base_twist_rate, np.nan),
        base_moment=(out.base_moment, np.nan),
        energy=(out.energy, np.nan),
        potential_energy=(out.potential_energy, np.nan),
        stable=(out.stable, False),
        stability_margin=(out.stability_margin, np.nan),
    )
    packed = {}
    for name, (values, fill) in fields.items():
        array = np.full((m, k) + values.shape[2:], fill, dtype=values.dtype)
        for j, index in enumerate(groups):
            index = index[:k]
            array[j, : len(index)] = values[j, index]
        packed[name] = array
    count = np.asarray([min(len(g), k) for g in groups])
    stable = packed["stable"]
    num_stable = stable.sum(axis=1)
    lowest = np.where(num_stable > 0, np.argmax(stable, axis=1), -1)
    return Equilibria(
        count=jnp.asarray(count),
        num_stable=jnp.asarray(num_stable),
        lowest_stable=jnp.asarray(lowest),
        **{name: jnp.asarray(v) for name, v in packed.items()},
    )


def equilibria(
    robot: Robot,
    rotation: ArrayLike,
    translation: ArrayLike | None = None,
    *,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    gravity: ArrayLike | None = None,
    starts_per_tube: int | None = None,
    scales: tuple[float, ...] = (1.0, 1.6),
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 60,
    distinct: float = 1e-6,
) -> Solution:
    r"""Every distinct equilibrium found at one actuation, sorted by potential energy.

    **Arguments:**

    - `robot`, `rotation`, `translation`, `tip_force`, `tip_moment`, `gravity`: as for
      [`solve`][].
    - `starts_per_tube`: shifts per outer tube of the start grid (default 12 for two
      tubes, 8 for three, 4 beyond), so there are `starts_per_tube ** (n - 1) *
      len(scales)` Newton solves (plus those of [`solve`][]'s branch choice), batched.
    - `scales`: factors applied to each rigid guess.
    - `integrator`, `rtol`, `atol`, `max_steps`: as for [`solve`][].
    - `distinct`: two roots are the same equilibrium when their unknowns differ by less
      than `distinct * (1 + max |x|)` (1/m).

    **Returns:** a [`Solution`][] whose fields have a leading axis of length $k \ge 0$,
    the number of distinct converged equilibria, lowest potential energy first; read
    `stable` and `stability_margin` for each. Index it with
    `jax.tree.map(lambda x: x[i], sols)`.

    This is a search, not a proof: an equilibrium whose basin no start reaches is missed.
    Not jittable itself (the number found is data-dependent); use [`equilibria_batch`][]
    for many actuations.
    """
    rotation, translation = check_actuation("equilibria", robot, rotation, translation)
    dtype = jnp.result_type(float)
    rtol = default_tolerance(dtype) if rtol is None else float(rtol)
    atol = default_tolerance(dtype) if atol is None else float(atol)
    given = _loads_kwargs(tip_force, tip_moment, gravity)
    out, groups, loaded = _multistart(
        "equilibria",
        robot,
        np.asarray(rotation, float)[None],
        np.asarray(translation, float)[None],
        {k: None if v is None else np.asarray(v, float)[None] for k, v in given.items()},
        starts_per_tube,
        scales,
        integrator,
        rtol,
        atol,
        int(max_steps),
        distinct,
        False,
        None,
    )
    index = groups[0]
    roots = np.concatenate(
        [
            out.base_twist_rate[0],
            out.base_moment[0, :, :2] / float(sum(t.bending_stiffness for t in robot.tubes)),
        ]
        if loaded
        else [out.base_twist_rate[0]],
        axis=-1,
    )[index]
    loads = make_loads("equilibria", robot, tip_force, tip_moment, gravity, dtype)
    # The full backbones of the distinct roots, one Newton step each from the root.
    size = max(1, 1 << max(len(index) - 1, 0).bit_length())  # padded: few compilations
    padded = (
        np.concatenate([roots, np.repeat(roots[:1], size - len(index), axis=0)])
        if len(index)
        else np.zeros((1, roots.shape[1]))
    )
    sols = _solve_from_each(
        robot,
        rotation,
        translation,
        loads,
        jnp.asarray(padded, dtype),
        integrator,
        rtol,
        atol,
        int(max_steps),
        static_substeps(integrator, robot),
    )
    return jtu.tree_map(lambda x: x[: len(index)], sols)


@jit
def _solve_from_each(robot, rotation, translation, loads, guesses, *options):
    *options, substeps = options
    return jax.vmap(
        lambda g: _solve(robot, rotation, translation, loads, g, *options, "nearest", substeps)
    )(guesses)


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
    each (as one [`equilibria_batch`][]), and reports the worst stability margin. Use
    [`two_tube_snap_free`][] for the closed form of two fully overlapping tubes; use the
    `stability_margin` of chosen actuations as a differentiable penalty in design
    optimisation.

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
    found = equilibria_batch(
        robot,
        rotations,
        trans,
        starts_per_tube=starts_per_tube,
        scales=scales,
        integrator=integrator,
        max_steps=max_steps,
        distinct=distinct,
    )
    margin = np.where(
        np.arange(found.stable.shape[1])[None] < np.asarray(found.count)[:, None],
        np.asarray(found.stability_margin),
        np.inf,
    )
    worst_each = margin.min(axis=1)
    where = int(np.argmin(worst_each))
    worst = float(worst_each[where])
    return SnapCheck(
        snap_free=bool(worst > 0),
        worst_margin=worst,
        worst_rotation=rotations[where],
        worst_translation=trans[where],
        rotations=rotations,
        translations=trans,
        num_equilibria=np.asarray(found.count),
    )
