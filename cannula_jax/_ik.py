r"""Inverse kinematics: the actuation that puts the tip at a target.

**Problem.** Find $q = (\alpha, \beta)$ in the valid set $Q$ (translation constraints and
user limits, see `_sampling`) minimising

$$c(q) = \tfrac12\|r(q)\|^2, \qquad r(q) = \begin{bmatrix} p^* - p(q) \\
w\,\log\!\big(R^* R(q)^\top\big)^\vee \end{bmatrix},$$

the orientation rows only when a target orientation $R^*$ is given ($w$ in m/rad weighs
radians against metres).

**Method.** Projected Levenberg--Marquardt with Marquardt's scaling: with $J$ the weighted
pose Jacobian of [`tip_jacobian`][] (so $dr/dq = -J$),

$$\big(J^\top J + \lambda\,\mathrm{diag}(J^\top J)\big)\,\delta = J^\top r, \qquad
q_{\text{trial}} = \Pi_Q(q + \delta).$$

The scaling makes the step independent of the units of each actuator (rad or m). The trial
is solved warm-started from the current equilibrium (its base twist rates), so the
iteration follows one branch like a continuation; it is accepted if the solve converged,
the equilibrium is stable (unless `require_stable=False`) and $c$ decreased, and then
$\lambda \leftarrow \lambda/3$; otherwise $\lambda \leftarrow 4\lambda$. $\Pi_Q$ clips the
rotations to their limits and projects the translations onto their polytope by Dykstra's
alternating projections onto its half-spaces, followed by one pass that restores the
constraints exactly (rounding).

**Starts.** A table of `num_seeds` quasi-random valid actuations is solved once (it does
not depend on the target, so under `jax.vmap` over targets it is computed once for the
batch); the iteration starts from the stable one whose tip is closest to the target (or
from `initial_actuation`). An attempt ends when it stalls (the damping exceeds $10^6$,
three accepted steps in a row reduce $c$ by less than $10^{-3}$ relative each, or the start
has no Jacobian) or uses up its share of the iterations; then the next nearest seed is
tried, up to `restarts` times. Near a reachable target the Gauss--Newton steps reduce $c$
by far more than that (quadratic convergence), so a plateau means a local minimum.

**Result.** Success when the position error is within `tolerance` (and the orientation
error within `orientation_tolerance`); "unreachable" when every attempt ended without
reaching it (each at a local minimum of the error or out of its share): the closest point
found over all attempts is returned; "max_iterations_reached" when `max_iterations` ran out
with attempts left. Everything is one `lax.while_loop`, so it jits and
vmaps; under `vmap` the batch runs until its slowest element stops.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._compile import jit
from ._custom_types import Array, ArrayLike, BoolScalar, Float, IntScalar, Scalar
from ._integrator import AbstractIntegrator, FixedSteps, static_substeps
from ._jacobian import jacobian_and_solution
from ._loads import make_loads
from ._robot import Robot
from ._sampling import ActuationLimits, actuation_limits, sample_actuations
from ._solution import Solution
from ._solve import _solve, default_tolerance


class IK_RESULTS(eqx.Enumeration):  # noqa: N801  (named like optimistix's RESULTS)
    """Status codes of [`inverse_kinematics`][] (`IKResult.status`)."""

    successful = "The tip reached the target within the tolerances."
    max_iterations_reached = (
        "The iteration cap was reached before the tip came within the tolerances; the "
        "actuation returned is the best one found. Try a larger `max_iterations`."
    )
    unreachable = (
        "Every start ended at a local minimum of the tip error (or used up its share of the "
        "iterations) without reaching the target: it appears unreachable (outside the "
        "workspace, or behind a limit), and the actuation returned gives the closest point "
        "found. More `restarts` or another `initial_actuation` may find a closer one."
    )
    no_initial_equilibrium = (
        "No (stable) equilibrium was found at the initial actuation, so there was nothing "
        "to iterate from. Give another `initial_actuation` (or none, to start from the "
        "nearest of the seed table)."
    )


class IKResult(eqx.Module):
    """What [`inverse_kinematics`][] returns.

    **Attributes:**

    - `rotation`, `translation`: `(n,)` the actuation found, rad and m (valid; rotations
      wrapped to $(-\\pi, \\pi]$ when not limited).
    - `tip_position`: `(3,)` m and `tip_rotation`: `(3, 3)` at that actuation.
    - `position_error`: $\\|p^* - p\\|$, m. `orientation_error`: the angle of $R^* R^\\top$,
      rad (0 when no target orientation was given).
    - `success`: bool, `status == IK_RESULTS.successful`.
    - `status`: an [`IK_RESULTS`][] code (`message` gives its text).
    - `num_iterations`: Levenberg--Marquardt iterations (forward solves with Jacobian).
    - `solution`: the [`Solution`][] at the actuation found.
    """

    rotation: Float[Array, " tubes"]
    translation: Float[Array, " tubes"]
    tip_position: Float[Array, " 3"]
    tip_rotation: Float[Array, "3 3"]
    position_error: Scalar
    orientation_error: Scalar
    success: BoolScalar
    status: IK_RESULTS
    num_iterations: IntScalar
    solution: Solution

    @property
    def message(self) -> str:
        """The status as text (for an unbatched result)."""
        return IK_RESULTS[self.status]


def _rotation_vector(M: Float[Array, "3 3"]) -> Float[Array, " 3"]:
    r"""$\log(M)^\vee$ for a rotation matrix $M$ (axis times angle)."""
    v = 0.5 * jnp.stack([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    sin = jnp.linalg.norm(v)
    cos = 0.5 * (jnp.trace(M) - 1.0)
    angle = jnp.arctan2(sin, cos)
    # angle / sin -> 1 as the angle -> 0; keep the division finite there.
    safe = jnp.where(sin > 1e-12, sin, 1.0)
    return jnp.where(sin > 1e-12, angle / safe, 1.0) * v


def _project_translation(limits: ActuationLimits, beta, sweeps: int = 30):
    r"""Euclidean projection onto $\{\beta: A\beta \le c\}$ (Dykstra), then exact repair."""
    n = beta.shape[0]
    rows, rhs = [], []
    eye = jnp.eye(n, dtype=beta.dtype)
    for i in range(n - 1):
        rows.append(eye[i] - eye[i + 1])  # beta_i <= beta_{i+1}
        rhs.append(jnp.zeros((), beta.dtype))
        rows.append(eye[i + 1] - eye[i])  # tips in order: beta_{i+1} - beta_i <= g_i
        rhs.append(limits.gaps[i])
    for i in range(n):
        rows.append(eye[i])
        rhs.append(limits.translation_upper[i])
        rows.append(-eye[i])
        rhs.append(-limits.translation_lower[i])
    A, c = jnp.stack(rows), jnp.stack(rhs)
    norms = jnp.sum(A * A, axis=1)

    def sweep(_, carry):
        x, corrections = carry

        def one(k, inner):
            x, corrections = inner
            y = x + corrections[k]
            excess = jnp.maximum(A[k] @ y - c[k], 0.0)
            x_new = y - excess / norms[k] * A[k]
            return x_new, corrections.at[k].set(y - x_new)

        return jax.lax.fori_loop(0, A.shape[0], one, (x, corrections))

    x, _ = jax.lax.fori_loop(0, sweeps, sweep, (beta, jnp.zeros((A.shape[0], n), beta.dtype)))
    return _repair_translation(limits, x)


def _repair_translation(limits: ActuationLimits, beta):
    """Clip outermost-first into the conditional intervals: exactly valid."""
    n = beta.shape[0]
    out = [None] * n
    out[n - 1] = jnp.clip(
        beta[n - 1], limits.translation_lower[n - 1], limits.translation_upper[n - 1]
    )
    for i in range(n - 2, -1, -1):
        lo = jnp.maximum(limits.translation_lower[i], out[i + 1] - limits.gaps[i])
        hi = jnp.maximum(jnp.minimum(limits.translation_upper[i], out[i + 1]), lo)
        out[i] = jnp.clip(beta[i], lo, hi)
    return jnp.stack(out)


def _wrap(angle):
    return jnp.pi - jnp.mod(jnp.pi - angle, 2 * jnp.pi)


class _Carry(eqx.Module):
    iteration: IntScalar  # forward solves with Jacobian so far, all attempts
    attempt: IntScalar  # which start (0 = nearest seed)
    local: IntScalar  # iterations of this attempt
    q: Array
    J: Array
    solution: Solution
    cost: Scalar
    damping: Scalar
    slow: IntScalar
    best_q: Array
    best_solution: Solution
    best_cost: Scalar
    reached: BoolScalar
    stalled: BoolScalar


@jit
def _inverse_kinematics(
    robot,
    target_position,
    target_orientation,
    seeds,
    limits: ActuationLimits,
    rotation_limited: bool,
    options: dict,
    settings: dict,
    loads,
) -> IKResult:
    n = robot.num_tubes
    m = 2 * n
    dtype = jnp.result_type(float)
    target_position = jnp.asarray(target_position, dtype)
    weight = settings["orientation_weight"]
    has_orientation = target_orientation is not None
    require_stable = settings["require_stable"]
    rows = 6 if has_orientation else 3
    scale = jnp.concatenate([jnp.ones(3, dtype), jnp.full((3,), weight, dtype)])[:rows]

    def residual(sol):
        r = target_position - sol.tip_position
        if has_orientation:
            r = jnp.concatenate(
                [r, weight * _rotation_vector(target_orientation @ sol.tip_rotation.T)]
            )
        return r

    def cost_of(sol):
        return 0.5 * jnp.sum(residual(sol) ** 2)

    def errors(sol):
        pos = jnp.linalg.norm(target_position - sol.tip_position)
        if has_orientation:
            ori = jnp.linalg.norm(_rotation_vector(target_orientation @ sol.tip_rotation.T))
        else:
            ori = jnp.zeros((), dtype)
        return pos, ori

    def usable(sol):
        return sol.converged & sol.stable if require_stable else sol.converged

    def project(q):
        alpha, beta = q[:n], q[n:]
        if rotation_limited:
            alpha = jnp.clip(alpha, limits.rotation_lower, limits.rotation_upper)
        else:
            alpha = _wrap(alpha)
        return jnp.concatenate([alpha, _project_translation(limits, beta)])

    def reached_of(sol):
        pos, ori = errors(sol)
        return (pos <= settings["tolerance"]) & (ori <= settings["orientation_tolerance"])

    # Starts: the usable seeds, nearest tip first (the given actuation is a table of one).
    seed_q, seed_sol = seeds
    ok = usable(seed_sol)
    seed_cost = jax.vmap(cost_of)(seed_sol)
    order = jnp.argsort(jnp.where(ok & jnp.isfinite(seed_cost), seed_cost, jnp.inf))
    num_starts = min(settings["restarts"] + 1, seed_q.shape[0])
    usable_starts = jnp.minimum(jnp.sum(ok), num_starts)
    start_ok = usable_starts > 0

    def start(k):
        index = order[k]
        return jnp.asarray(seed_q[index], dtype), jax.tree.map(lambda x: x[index], seed_sol)

    q0, sol0 = start(0)
    init = _Carry(
        iteration=jnp.zeros((), jnp.int32),
        attempt=jnp.zeros((), jnp.int32),
        local=jnp.zeros((), jnp.int32),
        q=q0,
        J=jnp.zeros((rows, m), dtype),
        solution=sol0,
        cost=jnp.asarray(jnp.inf, dtype),
        damping=jnp.asarray(settings["damping"], dtype),
        slow=jnp.zeros((), jnp.int32),
        best_q=q0,
        best_solution=sol0,
        best_cost=jnp.where(start_ok, cost_of(sol0), jnp.inf),
        reached=start_ok & reached_of(sol0),
        stalled=jnp.zeros((), bool),
    )

    def cond(c: _Carry):
        return start_ok & ~c.reached & ~c.stalled & (c.iteration < settings["max_iterations"])

    def body(c: _Carry):
        # The first iteration of an attempt only evaluates the Jacobian at its start
        # (cost is inf there), so that the loop holds one compiled Jacobian.
        first = c.local == 0
        r = residual(c.solution)
        A = c.J.T @ c.J
        g = c.J.T @ r
        diag = jnp.diag(A)
        diag = diag + 1e-12 * jnp.max(diag) + jnp.finfo(dtype).tiny
        step = jnp.linalg.solve(A + c.damping * jnp.diag(diag), g)
        q_trial = jnp.where(first, c.q, project(c.q + jnp.where(first, 0.0, step)))
        J_trial, sol_trial = jacobian_and_solution(
            robot, q_trial[:n], q_trial[n:], c.solution, options, loads
        )
        J_trial = J_trial[:rows] * scale[:, None]
        cost_trial = cost_of(sol_trial)
        good_trial = usable(sol_trial) & jnp.all(jnp.isfinite(J_trial))
        accept = good_trial & (cost_trial < c.cost)
        pick = lambda new, old: jax.tree.map(  # noqa: E731
            lambda a, b: jnp.where(accept, a, b), new, old
        )
        slow_step = accept & ~first & (c.cost - cost_trial <= 1e-3 * c.cost)
        slow = jnp.where(slow_step, c.slow + 1, jnp.where(accept, 0, c.slow))
        damping = jnp.where(first, c.damping, jnp.where(accept, c.damping / 3, c.damping * 4))
        damping = jnp.maximum(damping, 1e-9)
        solution = pick(sol_trial, c.solution)
        cost = jnp.where(accept, cost_trial, c.cost)
        q = pick(q_trial, c.q)
        better = accept & (cost_trial < c.best_cost)
        best = lambda new, old: jax.tree.map(  # noqa: E731
            lambda a, b: jnp.where(better, a, b), new, old
        )
        reached = accept & reached_of(sol_trial)
        # An attempt ends when it stalls (damping blown up, no progress, or no Jacobian
        # at its start) or uses up its share of the iterations; then the next start.
        stuck = (damping > 1e6) | (slow >= 3) | (first & ~good_trial)
        give_up = ~reached & (stuck | (c.local + 1 >= settings["per_attempt"]))
        attempt = jnp.where(give_up, c.attempt + 1, c.attempt)
        more = attempt < usable_starts
        restart = give_up & more
        q_next, sol_next = start(jnp.minimum(attempt, num_starts - 1))
        reset = lambda fresh, kept: jax.tree.map(  # noqa: E731
            lambda a, b: jnp.where(restart, a, b), fresh, kept
        )
        return _Carry(
            iteration=c.iteration + 1,
            attempt=attempt,
            local=jnp.where(restart, 0, c.local + 1),
            q=reset(q_next, q),
            J=pick(J_trial, c.J),
            solution=reset(sol_next, solution),
            cost=jnp.where(restart, jnp.inf, cost),
            damping=jnp.where(restart, settings["damping"], damping),
            slow=jnp.where(restart, 0, slow),
            best_q=best(q_trial, c.best_q),
            best_solution=best(sol_trial, c.best_solution),
            best_cost=jnp.where(better, cost_trial, c.best_cost),
            reached=reached,
            stalled=give_up & ~more,
        )

    final = jax.lax.while_loop(cond, body, init)
    sol = final.best_solution
    pos, ori = errors(sol)
    status = IK_RESULTS.where(
        final.stalled, IK_RESULTS.unreachable, IK_RESULTS.max_iterations_reached
    )
    status = IK_RESULTS.where(final.reached, IK_RESULTS.successful, status)
    status = IK_RESULTS.where(start_ok, status, IK_RESULTS.no_initial_equilibrium)
    return IKResult(
        rotation=final.best_q[:n],
        translation=final.best_q[n:],
        tip_position=sol.tip_position,
        tip_rotation=sol.tip_rotation,
        position_error=pos,
        orientation_error=ori,
        success=status == IK_RESULTS.successful,
        status=status,
        num_iterations=final.iteration,
        solution=sol,
    )


@jit
def _seed_table(robot, rotation, translation, options, loads):
    def one(a, b):
        return _solve(robot, a, b, loads, None, *options)

    sols = jax.vmap(one)(rotation, translation)
    return jnp.concatenate([rotation, translation], axis=-1), sols


def inverse_kinematics(
    robot: Robot,
    target_position: Float[ArrayLike, " 3"],
    target_orientation: Float[ArrayLike, "3 3"] | None = None,
    initial_actuation=None,
    *,
    rotation_limits: ArrayLike | None = None,
    translation_limits: ArrayLike | None = None,
    damping: float = 1e-3,
    max_iterations: int = 60,
    tolerance: float = 1e-4,
    orientation_tolerance: float = 1e-3,
    orientation_weight: float = 0.05,
    require_stable: bool = True,
    num_seeds: int = 256,
    restarts: int = 5,
    seed: int = 0,
    integrator: AbstractIntegrator = FixedSteps(),
    max_steps: int = 40,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    gravity: ArrayLike | None = None,
) -> IKResult:
    r"""The actuation that brings the tip to `target_position` (and `target_orientation`).

    Projected, damped least squares (Levenberg--Marquardt) on [`tip_jacobian`][],
    warm-starting every forward solve from the previous equilibrium; see the module
    docstring of `cannula_jax._ik` for the equations.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `target_position`: `(3,)` m, world frame.
    - `target_orientation`: optional `(3, 3)` rotation (body axes as columns).
    - `initial_actuation`: `(rotation, translation)` or a `(2n,)` array to start from.
      Default: the nearest stable tip of a table of `num_seeds` Sobol actuations.
    - `rotation_limits`, `translation_limits`: `(n, 2)` (lower, upper) per tube, rad and m.
      Rotations are unlimited (periodic) by default; translations always obey the
      constraints $\beta_1 \le \dots \le \beta_n \le 0$, tips in order, outermost tip
      $\ge 0$.
    - `damping`: initial Levenberg--Marquardt $\lambda$.
    - `max_iterations`: cap on iterations (each one a forward solve with its Jacobian).
    - `tolerance`: position tolerance, m (default 0.1 mm).
    - `orientation_tolerance`: rad. `orientation_weight`: m per rad in the cost.
    - `require_stable`: accept only stable equilibria (`Solution.stable`).
    - `num_seeds`, `seed`: size and randomisation of the seed table.
    - `restarts`: how many further seeds (next nearest first) to try when an attempt
      stalls or uses up its share, `max_iterations // (restarts + 1)`, of the iterations.
    - `integrator`, `max_steps`: passed to [`solve`][].
    - `tip_force`, `tip_moment`, `gravity`: world-frame loads held during the motion, as
      in [`solve`][] (IK under a known load: e.g. a tool's weight).

    **Returns:** an [`IKResult`][]. An unreachable target is not an error: it ends with
    `status == IK_RESULTS.unreachable` and the closest point found.

    Works under `jax.jit` and `jax.vmap` (over targets or initial actuations):
    `jax.vmap(lambda p: cj.inverse_kinematics(robot, p))(targets)`.
    """
    if not isinstance(robot, Robot):
        raise TypeError(
            f"inverse_kinematics: `robot` must be a cj.Robot; got {type(robot).__name__}."
        )
    n = robot.num_tubes
    if jnp.shape(target_position) != (3,):
        raise ValueError(
            "inverse_kinematics: `target_position` must have shape (3,) (m, world frame); "
            f"got {jnp.shape(target_position)}. Use jax.vmap for many targets."
        )
    if target_orientation is not None:
        if jnp.shape(target_orientation) != (3, 3):
            raise ValueError(
                "inverse_kinematics: `target_orientation` must be a (3, 3) rotation matrix; "
                f"got shape {jnp.shape(target_orientation)}."
            )
        target_orientation = jnp.asarray(target_orientation, jnp.result_type(float))
    for name, value in (
        ("tolerance", tolerance),
        ("orientation_tolerance", orientation_tolerance),
        ("damping", damping),
        ("orientation_weight", orientation_weight),
    ):
        if not float(value) > 0:
            raise ValueError(f"inverse_kinematics: `{name}` must be positive; got {value}.")
    if int(max_iterations) < 0:
        raise ValueError("inverse_kinematics: `max_iterations` must be >= 0.")
    limits = actuation_limits(robot, rotation_limits, translation_limits)
    q0 = None
    seeds = None
    if initial_actuation is not None:
        if isinstance(initial_actuation, tuple | list) and len(initial_actuation) == 2:
            a, b = (jnp.asarray(x, jnp.result_type(float)) for x in initial_actuation)
            if a.shape != (n,) or b.shape != (n,):
                raise ValueError(
                    "inverse_kinematics: `initial_actuation` = (rotation, translation) must "
                    f"be two ({n},) arrays; got shapes {a.shape} and {b.shape}."
                )
            q0 = jnp.concatenate([a, b])
        else:
            q0 = jnp.asarray(initial_actuation, jnp.result_type(float))
            if q0.shape != (2 * n,):
                raise ValueError(
                    "inverse_kinematics: `initial_actuation` must be (rotation, translation) "
                    f"or a ({2 * n},) array; got shape {q0.shape}."
                )
    # Each iteration continues from the previous equilibrium ("nearest" branch); the
    # stability check on acceptance keeps the iteration on stable branches.
    step_options = dict(integrator=integrator, max_steps=int(max_steps), branch="nearest")
    dtype = jnp.result_type(float)
    loads = make_loads("inverse_kinematics", robot, tip_force, tip_moment, gravity, dtype)
    tol = default_tolerance(dtype)
    seed_options = (
        integrator,
        tol,
        tol,
        int(max_steps),
        "nearest",
        static_substeps(integrator, robot),
    )
    if q0 is None:
        seed_rotation, seed_translation = sample_actuations(
            robot,
            int(num_seeds),
            seed=seed,
            rotation_limits=rotation_limits,
            translation_limits=translation_limits,
        )
        seed_rotation = jnp.asarray(seed_rotation, dtype)
        seed_translation = jnp.asarray(seed_translation, dtype)
    else:
        seed_rotation, seed_translation = q0[None, :n], q0[None, n:]
    # The seeds are solved without the target, so under vmap over targets once per batch.
    # Newton from the rigid guess only (no branch search: unstable seeds are skipped
    # anyway, and the table has plenty).
    seeds = _seed_table(robot, seed_rotation, seed_translation, seed_options, loads)
    settings = dict(
        damping=float(damping),
        max_iterations=int(max_iterations),
        tolerance=float(tolerance),
        orientation_tolerance=float(orientation_tolerance),
        orientation_weight=float(orientation_weight),
        require_stable=bool(require_stable),
        restarts=int(restarts),
        per_attempt=max(1, int(max_iterations) // (int(restarts) + 1)),
    )
    return _inverse_kinematics(
        robot,
        target_position,
        target_orientation,
        seeds,
        limits,
        rotation_limits is not None,
        step_options,
        settings,
        loads,
    )
