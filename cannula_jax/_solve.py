"""The public entry point: `solve`."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import ArrayLike, IntScalar
from ._integrator import AbstractIntegrator, FixedSteps, integrate
from ._precurvature import _concrete
from ._robot import Robot, actuation_is_valid, actuation_violations
from ._shooting import base_twist, find_root, rigid_guess, stacked_sections
from ._solution import RESULTS, ConvergenceError, Solution, UnstableEquilibriumWarning
from ._stability import focal_determinant, stability_margin
from ._vector_field import FullState, full_field, rotation_z


def _default_tolerance(dtype) -> float:
    # Residuals are twist rates in 1/m (typically 1-100). In float32 the integration
    # itself is only good to ~1e-6 relative, so asking for more never terminates.
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-4


def retry_shifts(num_tubes: int, dtype) -> np.ndarray:
    """The base-rotation shifts tried, in order, when the first equilibrium is unstable:
    each outer tube alone by +-pi/2, +-pi/4, +-3 pi/4."""
    rows = []
    for angle in (np.pi / 2, np.pi / 4, 3 * np.pi / 4):
        for j in range(1, num_tubes):
            for sign in (1.0, -1.0):
                row = np.zeros(num_tubes)
                row[j] = sign * angle
                rows.append(row)
    return np.asarray(rows, dtype=dtype).reshape(-1, num_tubes)


def _attempt(robot, rotation, translation, guess, integrator, secs, rtol, atol, max_steps):
    """One Newton solve and its stability, with no derivatives (used to choose a branch)."""
    robot, rotation, translation, guess = jax.lax.stop_gradient(
        (robot, rotation, translation, guess)
    )
    root = find_root(robot, rotation, translation, guess, integrator, secs, rtol, atol, max_steps)
    det = focal_determinant(robot, rotation, translation, root.value, integrator, secs)
    ok = (RESULTS.promote(root.result) == RESULTS.successful) & jnp.all(jnp.isfinite(root.value))
    return root.value, ok, stability_margin(det), root.stats["num_steps"]


def _choose_branch(robot, rotation, translation, guess, integrator, secs, rtol, atol, max_steps):
    """Base twist rates of a stable equilibrium if the starts find one.

    The first start is `guess`; if Newton from it fails or lands on an unstable
    equilibrium, the starts of `retry_shifts` are tried in order and the first stable
    equilibrium is taken (failing that, the first converged one). Returns the twist rates
    the index of the start they came from (0: `guess`) and the Newton steps of all starts.
    """
    # No derivatives flow through the choice (a while loop cannot be reverse-differentiated);
    # the caller converges once more from the result with the implicit adjoint.
    robot, rotation, translation, guess, secs = jax.lax.stop_gradient(
        (robot, rotation, translation, guess, secs)
    )
    shifts = jnp.concatenate(
        [jnp.zeros((1, robot.num_tubes), guess.dtype), retry_shifts(robot.num_tubes, guess.dtype)]
    )

    def start(k):
        # Computed only when the loop gets that far: the retries cost nothing when the
        # first equilibrium is stable.
        shifted = rigid_guess(robot, rotation + shifts[k], translation, integrator, secs)
        return jnp.where(k == 0, guess, shifted)

    # One loop for the first start and the retries, so that Newton is traced (and
    # compiled) once.
    def cond(carry):
        k, _, ok, margin, _, _ = carry
        return ~(ok & (margin > 0)) & (k < shifts.shape[0])

    def body(carry):
        k, zeta, ok, margin, taken, steps = carry
        z, ok_k, margin_k, steps_k = _attempt(
            robot, rotation, translation, start(k), integrator, secs, rtol, atol, max_steps
        )
        take = ok_k & ((margin_k > 0) | ~ok)
        return (
            k + 1,
            jnp.where(take, z, zeta),
            ok | ok_k,
            jnp.where(take, margin_k, margin),
            jnp.where(take, k, taken),
            steps + steps_k,
        )

    init = (0, guess, jnp.zeros((), bool), jnp.full((), -jnp.inf, guess.dtype), 0, 0)
    _, zeta, _, _, taken, steps = jax.lax.while_loop(cond, body, init)
    return zeta, taken, steps


def _solve_core(
    robot: Robot,
    rotation,
    translation,
    guess,
    integrator: AbstractIntegrator,
    rtol: float,
    atol: float,
    max_steps: int,
    branch: str,
) -> tuple[Solution, IntScalar]:
    """The solve, and the index of the start whose equilibrium was returned (0: the
    initial guess; see `_choose_branch`)."""
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    valid = actuation_is_valid(robot, rotation, translation)
    # An invalid actuation still runs (with a harmless stand-in) so that a batch keeps
    # its shape; the element is flagged below and its outputs are NaN.
    safe_translation = jnp.where(valid, translation, jnp.zeros_like(translation))
    safe_rotation = jnp.where(valid, rotation, jnp.zeros_like(rotation))
    secs = stacked_sections(robot, safe_translation)
    if guess is None:
        guess = rigid_guess(robot, safe_rotation, safe_translation, integrator, secs)
    guess = jnp.asarray(guess, dtype)
    taken = search_steps = jnp.zeros((), int)
    if branch == "stable":
        # Choose the branch without derivatives, then converge once more from it with the
        # implicit adjoint (one Newton step when already at the root), so that derivatives
        # are those of the chosen equilibrium.
        guess, taken, search_steps = _choose_branch(
            robot,
            safe_rotation,
            safe_translation,
            guess,
            integrator,
            secs,
            rtol,
            atol,
            max_steps,
        )
    root = find_root(
        robot, safe_rotation, safe_translation, guess, integrator, secs, rtol, atol, max_steps
    )
    zeta = root.value
    det = focal_determinant(robot, safe_rotation, safe_translation, zeta, integrator, secs)
    margin = stability_margin(det)

    GJ = robot.torsional_stiffness
    psi0 = base_twist(robot, safe_rotation, safe_translation, zeta)
    y0 = FullState(
        twist=psi0,
        cos=jnp.cos(psi0),
        sin=jnp.sin(psi0),
        torque=GJ * zeta,
        position=jnp.zeros(3, dtype),
        rotation=rotation_z(psi0[0]),
        energy=jnp.zeros((), dtype),
    )
    y1, ys = integrate(
        integrator,
        full_field,
        y0,
        secs,
        lambda section: (robot, safe_translation, section),
        save=True,
    )
    points = integrator.points_per_section
    fractions = jnp.arange(1, points + 1, dtype=dtype) / points
    s = (secs.lower[:, None] + fractions[None, :] * (secs.upper - secs.lower)[:, None]).reshape(-1)
    s = jnp.concatenate([jnp.zeros((1,), dtype), s])
    stack = lambda first, rest: jnp.concatenate([first[None], rest])  # noqa: E731
    tips = safe_translation + robot.lengths

    residual = y1.torque / GJ
    transmission = jnp.sum(0.5 * GJ * zeta**2 * (-safe_translation))
    finite = jnp.all(jnp.isfinite(residual)) & jnp.all(jnp.isfinite(y1.position))
    small = jnp.max(jnp.abs(residual)) <= 100 * (atol + rtol * jnp.max(jnp.abs(zeta)))
    result = RESULTS.promote(root.result)
    ok = result == RESULTS.successful
    result = RESULTS.where(ok & ~(finite & small), RESULTS.residual_too_large, result)
    result = RESULTS.where(valid, result, RESULTS.invalid_actuation)
    converged = result == RESULTS.successful
    nan_unless = lambda x: jnp.where(converged, x, jnp.nan)  # noqa: E731

    solution = Solution(
        s=jnp.where(valid, s, jnp.nan),
        position=nan_unless(stack(y0.position, ys.position)),
        rotation=nan_unless(stack(y0.rotation, ys.rotation)),
        twist=nan_unless(stack(y0.twist, ys.twist)),
        torque=nan_unless(stack(y0.torque, ys.torque)),
        present=s[:, None] <= tips[None, :],
        base_torque=nan_unless(GJ * zeta),
        base_twist_rate=nan_unless(zeta),
        energy=nan_unless(y1.energy + transmission),
        residual=jnp.where(valid, residual, jnp.nan),
        converged=converged,
        result=result,
        num_steps=search_steps + root.stats["num_steps"],
        stable=converged & (margin > 0),
        stability_margin=nan_unless(margin),
    )
    return solution, taken


@eqx.filter_jit
def _solve(*args) -> Solution:
    return _solve_core(*args)[0]


def check_actuation(caller: str, robot, rotation, translation):
    """Validate an actuation at the API boundary (shapes always; constraints if concrete)."""
    if not isinstance(robot, Robot):
        raise TypeError(f"{caller}: `robot` must be a cj.Robot; got {type(robot).__name__}.")
    n = robot.num_tubes
    if translation is None:
        translation = jnp.zeros((n,))
    for name, value in (("rotation", rotation), ("translation", translation)):
        if jnp.shape(value) != (n,):
            raise ValueError(
                f"{caller}: `{name}` must have shape ({n},), one entry per tube (innermost "
                f"first); got shape {jnp.shape(value)}."
            )
    concrete = [_concrete(rotation), _concrete(translation), _concrete(robot.lengths)]
    if all(c is not None for c in concrete):
        problems = actuation_violations(robot, concrete[0], concrete[1])
        if problems:
            raise ValueError(f"{caller}: invalid actuation: " + " ".join(problems))
    return rotation, translation


def solve(
    robot: Robot,
    rotation: ArrayLike,
    translation: ArrayLike | None = None,
    *,
    initial_guess: Solution | ArrayLike | None = None,
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 40,
    throw: bool = True,
    branch: str = "stable",
) -> Solution:
    r"""Solve for the equilibrium conformation of `robot` at one actuation.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `rotation`: `(n,)` base rotations $\alpha_i$, rad, innermost first.
    - `translation`: `(n,)` translations $\beta_i \le 0$, m: tube $i$'s base lies
      $-\beta_i$ behind the constraint point. Default: all zero.
    - `initial_guess`: a previous [`Solution`][] or `(n,)` base twist rates
      $u_{iz}(0) - \tau_i(0)$ to start Newton from. Default: the torsionally rigid
      first-order guess.
    - `integrator`: [`FixedSteps`][] (default) or [`Adaptive`][].
    - `rtol`, `atol`: Newton tolerances on the base twist rates (1/m); default 1e-10 in
      float64 and 1e-4 in float32.
    - `max_steps`: Newton iteration cap.
    - `throw`: raise [`ConvergenceError`][] if no equilibrium is found (and `ValueError`
      for an invalid actuation given outside `jit`). Use `throw=False` under `vmap` and
      read `converged` and `result` per element.
    - `branch`: which equilibrium to return when there are several (past the snapping
      threshold). `"stable"` (default): Newton from `initial_guess`; if that fails or
      the equilibrium is unstable (`Solution.stable`), Newton again from the rigid guesses
      at base rotations with one outer tube shifted by $\pm\pi/2, \pm\pi/4, \pm3\pi/4$,
      in that order, keeping the first stable equilibrium found. `"nearest"`: only the
      Newton solve from `initial_guess` (what continuation along a path wants, and the
      cheapest under `vmap`, where the retries of one element make the whole batch wait).
      An unstable result is reported by `stable == False` and, outside `jit`, an
      [`UnstableEquilibriumWarning`][]. [`equilibria`][] finds them all.

    **Returns:** a [`Solution`][].

    Works under `jax.jit`, `jax.vmap` (over the actuation and over robots of the same
    structure) and `jax.grad`/`jax.jacfwd`/`jax.jacrev` (derivatives of the root by
    implicit differentiation).
    """
    rotation, translation = check_actuation("solve", robot, rotation, translation)
    n = robot.num_tubes
    if isinstance(initial_guess, Solution):
        initial_guess = initial_guess.base_twist_rate
    if initial_guess is not None and jnp.shape(initial_guess) != (n,):
        raise ValueError(
            f"solve: `initial_guess` must be a Solution or have shape ({n},); got shape "
            f"{jnp.shape(initial_guess)}."
        )
    if branch not in ("stable", "nearest"):
        raise ValueError(f"solve: `branch` must be 'stable' or 'nearest'; got {branch!r}.")
    if isinstance(integrator, FixedSteps):
        integrator = integrator.for_robot(robot)
    dtype = jnp.result_type(float)
    rtol = _default_tolerance(dtype) if rtol is None else float(rtol)
    atol = _default_tolerance(dtype) if atol is None else float(atol)
    solution = _solve(
        robot, rotation, translation, initial_guess, integrator, rtol, atol, int(max_steps), branch
    )
    if throw:
        result = _concrete(solution.result._value)
        if result is None:
            # Traced (under the user's jit or vmap): raise at run time instead.
            solution = solution.result.error_if(solution, ~solution.converged)
        elif not np.all(result == RESULTS.successful._value):
            message = RESULTS[solution.result] if np.ndim(result) == 0 else "see `result`"
            raise ConvergenceError(
                f"solve: no equilibrium found: {message} Residual "
                f"{np.asarray(solution.residual)} 1/m after {np.asarray(solution.num_steps)} "
                "Newton steps. Try another `initial_guess` (e.g. the solution at a nearby "
                "actuation), a larger `max_steps`, or throw=False to inspect the result."
            )
    stable = _concrete(solution.stable)
    if stable is not None and np.ndim(stable) == 0 and bool(solution.converged) and not stable:
        warnings.warn(
            "solve: the equilibrium returned is unstable (stability_margin "
            f"{float(solution.stability_margin):.3g} <= 0): a real robot would snap away from "
            "it. "
            + (
                "No stable one was found from the default starts; try cj.equilibria."
                if branch == "stable"
                else "Use branch='stable' or cj.equilibria to find a stable one."
            ),
            UnstableEquilibriumWarning,
            stacklevel=2,
        )
    return solution
