r"""Following a path of actuations: continuation, loss of stability and snapping.

A real robot moved slowly along a path of actuations stays on the equilibrium branch it
is on for as long as that branch exists and is stable (quasi-static motion). At a fold
of the branch (the stability margin reaching zero, see `_stability`) the equilibrium
disappears and the robot *snaps* to another, stable one. [`sweep`][] reproduces this
with natural continuation: each point is solved by Newton warm-started from the previous
point's unknowns; if that fails or lands on an unstable equilibrium, the followed branch
has folded, and the robot's new state is the stable equilibrium that
`solve(..., branch="stable")` chooses from scratch (the lowest potential energy among its
starts). The path may move the actuation, the tip wrench, gravity, or several at once:
loading a robot gradually and reporting where it snaps is a sweep over `tip_force`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._custom_types import Array, Bool, Float, Int
from ._integrator import AbstractIntegrator, FixedSteps, static_substeps
from ._loads import Loads, make_loads
from ._robot import Robot
from ._solution import Solution
from ._solve import _solve_core, check_actuation, default_tolerance


class Sweep(eqx.Module):
    r"""The quasi-static response along a path of `k` actuations.

    **Attributes:**

    - `rotation`, `translation`: `(k, n)` the path.
    - `solution`: the [`Solution`][] at every point (fields with a leading axis `k`).
    - `tip_twist`: `(k, n)` $\psi_i(\ell_i)$, each tube's twist angle at its own tip, rad
      (the S-curve plots its differences against the base rotations').
    - `stable`, `stability_margin`, `converged`: `(k,)` of the state followed.
    - `snapped`: `(k,)` True at point `j` if the robot snapped between `j - 1` and `j`:
      the branch followed from `j - 1` no longer existed or was unstable at `j` (or
      Newton from it jumped by more than `jump` rad in a tip angle).
    - `continued_margin`: `(k,)` stability margin of the warm-started solution at each
      point before any snap (NaN where the warm start did not converge); it falls to
      zero as the followed branch approaches its fold.
    """

    rotation: Float[Array, "points tubes"]
    translation: Float[Array, "points tubes"]
    solution: Solution
    tip_twist: Float[Array, "points tubes"]
    stable: Bool[Array, " points"]
    stability_margin: Float[Array, " points"]
    converged: Bool[Array, " points"]
    snapped: Bool[Array, " points"]
    continued_margin: Float[Array, " points"]

    @property
    def snap_indices(self) -> Int[np.ndarray, " snaps"]:
        """Indices `j` of the points reached by a snap from `j - 1`."""
        return np.flatnonzero(np.asarray(self.snapped))

    @property
    def fold_indices(self) -> Int[np.ndarray, " folds"]:
        """Indices of the last point of a followed branch before it folded (`j - 1` for
        every snap at `j`)."""
        return self.snap_indices - 1


@jit
def _sweep(
    robot, rotations, translations, loads, integrator, rtol, atol, max_steps, jump, substeps
):
    dtype = jnp.result_type(float)
    rotations = jnp.asarray(rotations, dtype)
    translations = jnp.asarray(translations, dtype)
    n = robot.num_tubes
    width = n + (2 if loads is not None else 0)

    def step(carry, point):
        x, twist = carry
        rotation, translation, load = point
        # The first point, and any point after a failed one (NaN unknowns), start from
        # scratch: Newton from NaN stops at once and the branch choice takes over.
        solution, taken = _solve_core(
            robot,
            rotation,
            translation,
            load,
            x,
            integrator,
            rtol,
            atol,
            max_steps,
            "stable",
            substeps,
        )
        new_twist = solution.twist[-1]
        jumped = jnp.max(jnp.abs(new_twist - twist)) > jump
        snapped = solution.converged & ((taken > 0) | jumped) & jnp.all(jnp.isfinite(twist))
        x_new = solution.base_twist_rate
        if load is not None:
            scale = sum(t.bending_stiffness for t in robot.tubes)
            x_new = jnp.concatenate([x_new, solution.base_moment[:2] / scale])
        return (x_new, new_twist), (solution, snapped, taken)

    start = (jnp.full((width,), jnp.nan, dtype), jnp.full((n,), jnp.nan, dtype))
    _, (solutions, snapped, taken) = jax.lax.scan(step, start, (rotations, translations, loads))
    # The warm start's own margin: equal to the returned one when no retry was needed.
    continued = jnp.where(taken == 0, solutions.stability_margin, jnp.nan)
    return solutions, snapped, continued


def sweep(
    robot: Robot,
    rotations: Float[Array, "points tubes"],
    translations: Float[Array, "points tubes"] | None = None,
    *,
    tip_force=None,
    tip_moment=None,
    gravity=None,
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 40,
    jump: float = 0.5,
) -> Sweep:
    r"""Follow a path of actuations quasi-statically, reporting folds and snaps.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `rotations`: `(k, n)` base rotations along the path, rad; consecutive points should
      be close (a degree or two) for the continuation to follow a branch.
    - `translations`: `(k, n)` translations, m (default zero), or `(n,)` held fixed.
    - `tip_force`, `tip_moment`, `gravity`: world-frame loads as in [`solve`][], each
      `(3,)` held fixed or `(k, 3)` along the path (to load a robot gradually and see
      where it snaps, sweep `tip_force` with the actuation held fixed).
    - `integrator`, `rtol`, `atol`, `max_steps`: as for [`solve`][].
    - `jump`: a change of more than this in any tube's tip angle between consecutive
      points (rad) counts as a snap even if Newton converged from the warm start.

    **Returns:** a [`Sweep`][]. Plot it with [`plot_sweep`][] (tip angle against base
    angle: the S-curve). Runs as one jitted `lax.scan`.
    """
    rotations = jnp.asarray(rotations)
    n = robot.num_tubes
    if rotations.ndim != 2 or rotations.shape[1] != n or rotations.shape[0] < 1:
        raise ValueError(
            f"sweep: `rotations` must have shape (k, {n}), one row per point of the path; got "
            f"{rotations.shape}."
        )
    k = rotations.shape[0]
    if translations is None:
        translations = jnp.zeros((n,))
    translations = jnp.asarray(translations)
    if translations.shape == (n,):
        translations = jnp.broadcast_to(translations, (k, n))
    if translations.shape != (k, n):
        raise ValueError(
            f"sweep: `translations` must have shape ({k}, {n}) or ({n},); got {translations.shape}."
        )
    rows = np.asarray(rotations), np.asarray(translations)
    for j in range(k):
        check_actuation(f"sweep (point {j})", robot, rows[0][j], rows[1][j])
    dtype = jnp.result_type(float)
    given = {}
    for name, value in (("tip_force", tip_force), ("tip_moment", tip_moment), ("gravity", gravity)):
        if value is None:
            given[name] = None
            continue
        value = jnp.asarray(value, dtype)
        if value.shape == (3,):
            value = jnp.broadcast_to(value, (k, 3))
        if value.shape != (k, 3):
            raise ValueError(
                f"sweep: `{name}` must have shape (3,) (held fixed) or ({k}, 3) (one row per "
                f"point); got {value.shape}."
            )
        given[name] = value
    first = {name: None if v is None else v[0] for name, v in given.items()}
    loads = make_loads("sweep", robot, **first, dtype=dtype)
    if loads is not None:
        loads = Loads(**given)
    rtol = default_tolerance(dtype) if rtol is None else float(rtol)
    atol = default_tolerance(dtype) if atol is None else float(atol)
    solutions, snapped, continued = _sweep(
        robot,
        rotations,
        translations,
        loads,
        integrator,
        rtol,
        atol,
        int(max_steps),
        float(jump),
        static_substeps(integrator, robot),
    )
    return Sweep(
        rotation=rotations,
        translation=translations,
        solution=solutions,
        tip_twist=solutions.twist[:, -1, :],
        stable=solutions.stable,
        stability_margin=solutions.stability_margin,
        converged=solutions.converged,
        snapped=snapped,
        continued_margin=continued,
    )
