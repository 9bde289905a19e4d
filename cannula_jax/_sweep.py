r"""Following a path of actuations: continuation, loss of stability and snapping.

A real robot moved slowly along a path of actuations stays on the equilibrium branch it
is on for as long as that branch exists and is stable (quasi-static motion). At a fold
of the branch (the stability margin reaching zero, see `_stability`) the equilibrium
disappears and the robot *snaps* to another, stable one. [`sweep`][] reproduces this
with natural continuation: each point is solved by Newton warm-started from the previous
point's base twist rates; if that fails or lands on an unstable equilibrium, the followed
branch has folded, and the robot's new state is the first stable equilibrium found by the
retries of `solve(..., branch="stable")`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, Bool, Float, Int
from ._integrator import AbstractIntegrator, FixedSteps
from ._robot import Robot
from ._shooting import rigid_guess, stacked_sections
from ._solution import Solution
from ._solve import _default_tolerance, _solve_core, check_actuation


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


@eqx.filter_jit
def _sweep(robot, rotations, translations, integrator, rtol, atol, max_steps, jump):
    dtype = jnp.result_type(float)
    rotations = jnp.asarray(rotations, dtype)
    translations = jnp.asarray(translations, dtype)

    def step(carry, actuation):
        zeta, twist = carry
        rotation, translation = actuation
        # The first point, and any point after a failed one (NaN twist rates), start from
        # the rigid guess.
        secs = stacked_sections(robot, translation)
        fallback = rigid_guess(robot, rotation, translation, integrator, secs)
        guess = jnp.where(jnp.all(jnp.isfinite(zeta)), zeta, fallback)
        solution, taken = _solve_core(
            robot, rotation, translation, guess, integrator, rtol, atol, max_steps, "stable"
        )
        new_twist = solution.twist[-1]
        jumped = jnp.max(jnp.abs(new_twist - twist)) > jump
        snapped = solution.converged & ((taken > 0) | jumped) & jnp.all(jnp.isfinite(twist))
        return (solution.base_twist_rate, new_twist), (solution, snapped, taken)

    n = robot.num_tubes
    start = (jnp.full((n,), jnp.nan, dtype), jnp.full((n,), jnp.nan, dtype))
    _, (solutions, snapped, taken) = jax.lax.scan(step, start, (rotations, translations))
    # The warm start's own margin: equal to the returned one when no retry was needed.
    continued = jnp.where(taken == 0, solutions.stability_margin, jnp.nan)
    return solutions, snapped, continued


def sweep(
    robot: Robot,
    rotations: Float[Array, "points tubes"],
    translations: Float[Array, "points tubes"] | None = None,
    *,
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
    if isinstance(integrator, FixedSteps):
        integrator = integrator.for_robot(robot)
    dtype = jnp.result_type(float)
    rtol = _default_tolerance(dtype) if rtol is None else float(rtol)
    atol = _default_tolerance(dtype) if atol is None else float(atol)
    solutions, snapped, continued = _sweep(
        robot, rotations, translations, integrator, rtol, atol, int(max_steps), float(jump)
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
