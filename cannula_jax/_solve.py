"""The public entry point: `solve`."""

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._custom_types import ArrayLike, IntScalar
from ._guess import start_table
from ._integrator import AbstractIntegrator, FixedSteps, static_substeps
from ._loads import Loads, internal_force, make_loads
from ._precurvature import _concrete
from ._robot import (
    Robot,
    actuation_is_valid,
    actuation_violations,
    concrete_lengths,
    tip_arc_lengths,
)
from ._search import lanes
from ._shooting import (
    base_twist,
    bending_scale,
    conditions,
    newton_delta,
    shoot,
    stacked_sections,
    total_energy,
)
from ._solution import RESULTS, ConvergenceError, Solution, UnstableEquilibriumWarning
from ._vector_field import Field, rotation_z

#: Lumped-model minima tried as starts by the branch choice (see `_guess`).
PRIMARY_STARTS = 4
#: Load steps of the loaded search's continuation block (see `_search`).
LOAD_STEPS = 10


def default_tolerance(dtype) -> float:
    # Residuals are twist rates in 1/m (typically 1-100). In float32 the integration
    # itself is only good to ~1e-6 relative, so asking for more never terminates.
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-4


def prepare(robot: Robot, rotation, translation, loads: Loads | None):
    """Validity, stand-ins for invalid inputs, the field and the sections of one
    configuration (shared by `solve` and `solve_batch`)."""
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    actuation_ok = actuation_is_valid(robot, rotation, translation)
    parameters_ok = robot.is_valid()
    # An invalid element still runs (an invalid actuation with a harmless stand-in) so that
    # a batch keeps its shape; it is flagged and its outputs are NaN. Out-of-range tube
    # parameters are only flagged: their element's numbers are garbage, never a batch's.
    ok = actuation_ok & parameters_ok
    translation = jnp.where(ok, translation, jnp.zeros_like(translation))
    rotation = jnp.where(ok, rotation, jnp.zeros_like(rotation))
    field = Field(robot, translation, loads)
    secs = stacked_sections(robot, translation, loads)
    return actuation_ok, parameters_ok, rotation, field, secs


def unknowns_from_guess(robot: Robot, guess, loaded: bool, dtype):
    """The shooting unknowns from a `Solution` or an array (twist rates, and with loads
    the base bending moment over $\\sum E_iI_i$; missing moment unknowns are zero)."""
    n = robot.num_tubes
    if guess is None:
        return None
    if isinstance(guess, Solution):
        zeta = jnp.asarray(guess.base_twist_rate, dtype)
        if not loaded:
            return zeta
        scale = sum(t.bending_stiffness for t in robot.tubes)
        return jnp.concatenate([zeta, jnp.asarray(guess.base_moment[:2], dtype) / scale])
    guess = jnp.asarray(guess, dtype)
    if loaded and guess.shape == (n,):
        guess = jnp.concatenate([guess, jnp.zeros(2, dtype)])
    return guess


class _Options(eqx.Module):
    """The static settings of a solve (hashable, no arrays)."""

    integrator: AbstractIntegrator
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    branch: str = eqx.field(static=True)
    warm: bool = eqx.field(static=True)
    substeps: int | None = eqx.field(static=True)

    def substeps_for(self, robot):
        return self.integrator.substeps(robot) if self.substeps is None else self.substeps


def _search(inputs):
    """The branch choice for one configuration, without derivatives: `(x, aux)`."""
    field, rotation, secs, ok, guess, options = inputs[:6]
    integrator = options.integrator
    substeps = options.substeps_for(field.robot)
    if options.warm and options.branch == "nearest":
        # Newton from the warm start only: no other start is ever needed.
        table, primary, slots = guess[None], jnp.zeros((), int), 0
    else:
        table, primary = start_table(field, rotation, secs, integrator, substeps, PRIMARY_STARTS)
        slots = PRIMARY_STARTS
        if options.warm:
            table = jnp.concatenate([guess[None], table])
    found = lanes(
        lambda e, scale: (field.scaled(scale), rotation, secs),
        table[None],
        primary[None],
        ok[None],
        warm=options.warm,
        branch=options.branch,
        primary_slots=slots,
        continuation=LOAD_STEPS if field.loaded and slots else 0,
        integrator=integrator,
        substeps=substeps,
        rtol=options.rtol,
        atol=options.atol,
        max_steps=options.max_steps,
        lanes=1,
        keep_jacobian=True,
    )
    found = jax.tree.map(lambda v: v[0], found)
    return found.pop("x"), found


def _conditions_at(x, aux, inputs):
    """The tip conditions at `x`: the equation whose root `_search` finds."""
    del aux
    field, rotation, secs, _, _, options = inputs[:6]
    substeps = options.substeps_for(field.robot)
    end = shoot(field, rotation, x, secs, options.integrator, substeps).end
    return conditions(field, end)


def _solve_core(
    robot: Robot,
    rotation,
    translation,
    loads: Loads | None,
    guess,
    integrator: AbstractIntegrator,
    rtol: float,
    atol: float,
    max_steps: int,
    branch: str,
    substeps: int | None = None,
) -> tuple[Solution, IntScalar]:
    """The solve, and the index of the start whose equilibrium was returned (0: the
    warm start, or the lumped model's lowest minimum; see `_search`)."""
    dtype = jnp.result_type(float)
    # Imported here, not with the package (see `_integrator._diffrax`).
    import optimistix as optx

    options = _Options(integrator, rtol, atol, max_steps, branch, guess is not None, substeps)
    # Once, for the search, its derivatives and the pass at the root: the field and the
    # sections carry the derivatives of the robot, the actuation and the loads.
    actuation_ok, parameters_ok, rotation, field, secs = prepare(
        robot, rotation, translation, loads
    )
    # The branch is chosen by a search that is not differentiated (a while loop cannot be
    # reverse-differentiated, and its iterates are no business of the derivatives); the
    # root gets its derivatives from the implicit function theorem on the tip conditions
    # (optimistix's implicit adjoint), so they are those of the chosen equilibrium.
    x, found = optx.ImplicitAdjoint().apply(
        _search,
        _conditions_at,
        (field, rotation, secs, actuation_ok & parameters_ok, guess, options),
        frozenset(),
    )
    robot, translation = field.robot, field.translation
    substeps = options.substeps_for(robot)

    end, ys, margin, jacobian = closing_pass(
        field,
        rotation,
        x,
        secs,
        integrator,
        substeps,
        found,
        save=True,
        differentiable=True,
    )
    error = jax.lax.stop_gradient(
        _error_estimate(field, rotation, x, secs, integrator, substeps, end.position, jacobian)
    )
    n = robot.num_tubes
    GJ = robot.torsional_stiffness
    zeta = x[:n]
    points = integrator.points_per_section
    fractions = jnp.arange(1, points + 1, dtype=dtype) / points
    s = (secs.lower[:, None] + fractions[None, :] * (secs.upper - secs.lower)[:, None]).reshape(-1)
    s = jnp.concatenate([jnp.zeros((1,), dtype), s])
    stack = lambda first, rest: jnp.concatenate([first[None], rest])  # noqa: E731
    tips = tip_arc_lengths(robot, translation)

    # The backbone: p, the innermost tube's frame R = F Rz(psi_1), psi_i, m_i and the world
    # moment m = F (mu_x, mu_y, sum m_i), with s = 0 prepended.
    frame, twist, torque = ys.frame, ys.twist, ys.torque
    rotation_saved = frame @ jax.vmap(rotation_z)(twist[:, 0])
    bending = ys.moment if ys.moment is not None else jnp.zeros((twist.shape[0], 2), dtype)
    local = jnp.concatenate([bending, jnp.sum(torque, axis=-1, keepdims=True)], axis=-1)
    moment = jnp.einsum("kij,kj->ki", frame, local)
    psi0 = base_twist(field, rotation, zeta)
    out = outcome(field, x, end, found["converged"], actuation_ok, parameters_ok, rtol, atol)
    base_moment, converged = out["base_moment"], out["converged"]
    nan_unless = lambda v: jnp.where(converged, v, jnp.nan)  # noqa: E731
    valid = actuation_ok & parameters_ok
    solution = Solution(
        s=jnp.where(valid, s, jnp.nan),
        position=nan_unless(stack(jnp.zeros(3, dtype), ys.position)),
        rotation=nan_unless(stack(rotation_z(psi0[0]), rotation_saved)),
        twist=nan_unless(stack(psi0, twist)),
        torque=nan_unless(stack(GJ * zeta, torque)),
        moment=nan_unless(stack(base_moment, moment)),
        present=s[:, None] <= tips[None, :],
        base_torque=nan_unless(GJ * zeta),
        base_twist_rate=nan_unless(zeta),
        base_force=nan_unless(out["base_force"]),
        base_moment=nan_unless(base_moment),
        energy=nan_unless(out["energy"]),
        work=nan_unless(out["work"]),
        residual=jnp.where(valid, out["residual"], jnp.nan),
        converged=converged,
        result=out["result"],
        num_steps=found["count"],
        stable=converged & (margin > 0),
        stability_margin=nan_unless(margin),
        multistable=converged & found["multistable"],
        error_estimate=nan_unless(error),
    )
    return solution, found["start"]


def closing_pass(
    field, rotation, x, secs, integrator, substeps, found, *, save, differentiable, active=None
):
    """The pass at the root `x` of the search's result `found`: `(end, saved, margin,
    jacobian)`, the state at the tip, (with `save`) the backbone, the stability margin and
    the tip conditions' Jacobian (`None` unless the search kept it or there are loads).

    Without loads the pass has no tangents: the search's last Newton step, one step before
    the root (accepted within $10^4$ tolerances of it), has the margin and the Jacobian, the
    margin to about $10^{-6}$ relative, far below what decides a sign; the margin's
    derivatives are those at the root (`_margin_at_root`), and the pass's loops are those
    of an undifferentiated pass whatever `differentiable` says (`_backbone`: its derivative
    is a differentiable pass). With loads that step has only the focal determinant, and
    this pass reads the boundary form (see `_shooting.shoot`), with the loops `differentiable`
    asks for.
    """
    loaded = field.loaded
    if not loaded:
        end, saved = _backbone(field, rotation, x, secs, integrator, substeps, save, active)
        margin = _margin_at_root(found["margin"], field, rotation, x, secs, integrator, substeps)
        return end, saved, margin, found.get("jacobian")
    shot = shoot(
        field,
        rotation,
        x,
        secs,
        integrator,
        substeps,
        tangents=True,
        kinematics=True,
        energy=True,
        save=save,
        active=active,
        differentiable=differentiable,
    )
    return shot.end, shot.saved, shot.margin, shot.jacobian


def _backbone(field, rotation, x, secs, integrator, substeps, save, active):
    """The unloaded closing pass, `(end, saved)`, with the loops of a pass that is not
    differentiated (of dynamic length): a pass whose loops reverse-mode autodiff goes
    through (static lengths, the surplus trips skipped) is traced only where the solution
    is differentiated, as its derivative (as for `_margin_at_root`). Measured in one
    process against the differentiable pass (four comparisons, 2-core VM): the default
    `solve` 1.01-1.09x (paper robot), 1.01-1.07x (staggered) and 0.99-1.06x (four tubes)
    faster."""
    # A static step count stays a Python int (an argument would become a traced one).
    static = substeps if isinstance(substeps, int) else None

    def run(field, rotation, x, secs, traced, differentiable):
        shot = shoot(
            field,
            rotation,
            x,
            secs,
            integrator,
            traced if static is None else static,
            kinematics=True,
            energy=True,
            save=save,
            active=active,
            differentiable=differentiable,
        )
        return shot.end, shot.saved

    @jax.custom_jvp
    def backbone(field, rotation, x, secs, traced):
        return run(field, rotation, x, secs, traced, False)

    @backbone.defjvp
    def backbone_jvp(primals, tangents):
        *args, traced = primals
        return jax.jvp(lambda *a: run(*a, traced, True), tuple(args), tuple(tangents[: len(args)]))

    return backbone(field, rotation, x, secs, substeps if static is None else None)


def _margin_at_root(value, field, rotation, x, secs, integrator, substeps):
    """`value` (the search's margin, one Newton step from the root `x`), with the
    derivatives of the margin at the root: a tangent pass is traced only where the
    solution is differentiated (a design may optimise its stability margin)."""

    # A static step count stays a Python int (an argument would become a traced one).
    static = substeps if isinstance(substeps, int) else None

    @jax.custom_jvp
    def margin(value, field, rotation, x, secs, traced):
        del field, rotation, x, secs, traced
        return value

    @margin.defjvp
    def margin_jvp(primals, tangents):
        value, *args = primals
        _, *directions = tangents

        def at_root(field, rotation, x, secs, traced):
            steps = traced if static is None else static
            return shoot(field, rotation, x, secs, integrator, steps, tangents=True).margin

        _, derivative = jax.jvp(at_root, tuple(args), tuple(directions))
        return value, derivative

    return margin(value, field, rotation, x, secs, substeps if static is None else None)


def outcome(field, x, end, found, actuation_ok, parameters_ok, rtol, atol) -> dict:
    r"""What every solve reports at its root `x` (state `end` at the tip): the result code,
    the tip conditions, the elastic energy (with the transmissions), the work of the
    forces, and the base reaction $n(0)$, $m(0) = (S x_{n+1}, S x_{n+2}, \sum_i G_iJ_i
    \zeta_i)$ (world frame: $F(0) = I$)."""
    dtype = x.dtype
    n = field.n
    zeta = x[:n]
    residual = conditions(field, end)
    elastic, work = total_energy(field, x, end)
    base_bending = bending_scale(field) * x[n:] if field.loaded else jnp.zeros(2, dtype)
    base_moment = jnp.concatenate([base_bending, jnp.sum(field.GJ * zeta)[None]])
    base_force = jnp.zeros(3, dtype)
    if field.loaded:
        beyond = (field.tips > 0).astype(dtype)
        base_force = internal_force(field.loads, field.line_mass, field.tips, beyond, 0.0)
    finite = jnp.all(jnp.isfinite(residual)) & jnp.all(jnp.isfinite(end.position))
    small = jnp.max(jnp.abs(residual)) <= 100 * (atol + rtol * jnp.max(jnp.abs(x)))
    result = RESULTS.where(found, RESULTS.successful, RESULTS.nonlinear_max_steps_reached)
    ok = result == RESULTS.successful
    result = RESULTS.where(ok & ~(finite & small), RESULTS.residual_too_large, result)
    result = RESULTS.where(actuation_ok, result, RESULTS.invalid_actuation)
    result = RESULTS.where(parameters_ok, result, RESULTS.invalid_parameters)
    return dict(
        result=result,
        converged=result == RESULTS.successful,
        residual=residual,
        energy=elastic,
        work=work,
        base_force=base_force,
        base_moment=base_moment,
    )


def _error_estimate(field, rotation, x, secs, integrator, substeps, tip, jacobian):
    r"""The tip's discretisation error, by step doubling at the root: the tip with twice the
    steps at the root of the finer discretisation, against the tip with the default steps.
    The finer root is one Newton step away, $x_2 = x - d$ with $d = J^{-1}c_2(x)$ and $J$
    the default discretisation's Jacobian (it differs from the finer one's by the
    discretisation error, so $x_2$ is the finer root to second order in that error). For
    an order-$q$ method the error of the coarse tip is $|p - p_2(x_2)|\,2^q/(2^q - 1)$;
    $q = 4$ (the embedded order) keeps the estimate on the safe side. NaN for integrators
    other than [`FixedSteps`][].

    Under the per-section rule the finer tip is taken to first order in $d$ (tiny: the
    discretisation's shift of the root), with the default discretisation's derivative:
    $p_2(x_2) = p_2(x) + p(x - d) - p(x)$, the error of that $O(|d|^2)$ and
    $O(|d|\,|p_2' - p'|)$. So the second pass runs the default steps, not twice them: one
    loop of a pass at twice the steps and one at the default steps (a traced factor on the
    counts, one compiled integration), three quarters of the steps of two finer passes,
    which had been 30 % of the paper robot's warm `solve` (1 340 of its 4 440 kernels)."""
    if not isinstance(integrator, FixedSteps):
        return jnp.full((), jnp.nan, x.dtype)
    field, rotation, x, secs, tip, jacobian = jax.lax.stop_gradient(
        (field, rotation, x, secs, tip, jacobian)
    )
    per_section = integrator.per_section and integrator.steps is None
    if per_section:
        # Exactly twice the steps on every section: each section's error falls by 2^q. (A
        # uniform finer pass, twice the largest count on every section, took 2.7x the
        # steps on the four-tube robot, whose default solve took 1.58 ms with it and 1.44
        # ms with this, in turn in one process.) Pass 1 has the factor 1/2: the default
        # steps, to the last bit (2 * 0.5 is 1).
        fine = dataclasses.replace(integrator, refine=2 * integrator.refine)
        fine_substeps = substeps
    elif isinstance(substeps, int):
        # Twice the steps as twice the points of one step each (nothing is saved here):
        # a loop of substeps inside each interval would copy the whole state per step.
        steps = 2 * integrator.points_per_section * substeps
        fine, fine_substeps = FixedSteps(integrator.solver, steps=steps), 1
    else:
        fine = dataclasses.replace(integrator, per_section=False)
        fine_substeps = 2 * substeps

    def fine_pass(i, carry):
        # Pass 0 at x gives the Newton step to the finer root; pass 1 there gives its tip,
        # with the default steps under the per-section rule (see above), else the finer.
        # One loop of two passes, not two passes: the compiled program has one copy of
        # the integration (both integrate the kinematics: under the per-section rule both
        # tips are read, otherwise pass 0's is not).
        at, _, first = carry
        factor = jnp.where(i == 0, 1.0, 0.5).astype(x.dtype) if per_section else None
        end = shoot(
            field,
            rotation,
            at,
            secs,
            fine,
            fine_substeps,
            kinematics=True,
            differentiable=False,
            factor=factor,
        ).end
        # By unrolled elimination, not LAPACK: a custom call (or a `dot`) in the loop would
        # keep XLA:CPU from compiling the loop as one kernel, and inverting outside it
        # costs a solve three LAPACK kernels (about 15 us of 0.35 ms on one core).
        step = newton_delta(jacobian, conditions(field, end))
        first = jnp.where(i == 0, end.position, first)
        return jnp.where(i == 0, x - step, at), end.position, first

    _, second, first = jax.lax.fori_loop(0, 2, fine_pass, (x, tip, tip))
    tip_fine = first + (second - tip) if per_section else second
    return jnp.max(jnp.abs(tip - tip_fine)) * 16.0 / 15.0


@jit
def _solve(*args) -> Solution:
    return _solve_core(*args)[0]


def _as_array(value, dtype):
    """`jnp.asarray(value, dtype)`, skipped where `value` already is one (an eager
    conversion is a JAX dispatch, microseconds on the per-call path)."""
    if isinstance(value, jax.Array) and value.dtype == dtype:
        return value
    return jnp.asarray(value, dtype)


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
    concrete = [_concrete(rotation), _concrete(translation), concrete_lengths(robot)]
    if all(c is not None for c in concrete):
        problems = actuation_violations(robot, concrete[0], concrete[1])
        if problems:
            raise ValueError(f"{caller}: invalid actuation: " + " ".join(problems))
    return rotation, translation


def check_guess(caller: str, robot, guess, loaded: bool):
    n = robot.num_tubes
    if guess is None or isinstance(guess, Solution):
        return
    shapes = [(n,), (n + 2,)] if loaded else [(n,)]
    if jnp.shape(guess) not in shapes:
        expected = " or ".join(str(s) for s in shapes)
        raise ValueError(
            f"{caller}: `initial_guess` must be a Solution or have shape {expected}; got "
            f"shape {jnp.shape(guess)}."
        )


def check_branch(caller: str, branch: str):
    if branch not in ("stable", "nearest"):
        raise ValueError(f"{caller}: `branch` must be 'stable' or 'nearest'; got {branch!r}.")


def solve(
    robot: Robot,
    rotation: ArrayLike,
    translation: ArrayLike | None = None,
    *,
    tip_force: ArrayLike | None = None,
    tip_moment: ArrayLike | None = None,
    gravity: ArrayLike | None = None,
    initial_guess: Solution | ArrayLike | None = None,
    integrator: AbstractIntegrator = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 40,
    throw: bool = True,
    branch: str = "stable",
) -> Solution:
    r"""Solve for the equilibrium conformation of `robot` at one actuation (and load).

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `rotation`: `(n,)` base rotations $\alpha_i$, rad, innermost first.
    - `translation`: `(n,)` translations $\beta_i \le 0$, m: tube $i$'s base lies
      $-\beta_i$ behind the constraint point. Default: all zero.
    - `tip_force`, `tip_moment`: `(3,)` world-frame force (N) and moment (N m) on the
      innermost tube's tip. `gravity`: `(3,)` world-frame acceleration, m/s^2 (every tube
      needs a `density`). Default: none (the unloaded model, which is cheaper; a zero load
      gives the same equilibrium to round-off).
    - `initial_guess`: a previous [`Solution`][] (or its shooting unknowns) to start
      Newton from. Default: none (from scratch).
    - `integrator`: [`FixedSteps`][] (default) or [`Adaptive`][].
    - `rtol`, `atol`: Newton tolerances on the unknowns (1/m); default 1e-10 in float64 and
      1e-4 in float32.
    - `max_steps`: Newton iteration cap per start (the lumped model's further minima, tried
      after the first, get at most 12 steps: `_search.SECONDARY_MAX_STEPS`).
    - `throw`: raise [`ConvergenceError`][] if no equilibrium is found (and `ValueError`
      for an invalid actuation given outside `jit`). Use `throw=False` under `vmap` and
      read `converged` and `result` per element.
    - `branch`: which equilibrium to return when there are several (past the snapping
      threshold).
        - `"stable"` (default): from scratch, the **stable equilibrium of lowest potential
          energy** among those reached from the starts (the rigid guesses at the minima of a
          lumped torsion model, see `_guess`; a single start where that model has a single
          minimum); `multistable` says whether another stable one was seen. With an
          `initial_guess`, the equilibrium Newton reaches from it if that is stable
          (continuation along a path), else the from-scratch choice. If no start reaches a
          stable equilibrium, further starts (one outer tube turned by $\pm\pi/2$,
          $\pm\pi/4$, $\pm3\pi/4$) are tried until one does.
        - `"nearest"`: only Newton from `initial_guess` (or from the first start).
      An unstable result is reported by `stable == False` and, outside `jit`, an
      [`UnstableEquilibriumWarning`][]. [`equilibria`][] finds them all.

    **Returns:** a [`Solution`][].

    Works under `jax.jit`, `jax.vmap` (over the actuation, the loads and robots of the same
    structure) and `jax.grad`/`jax.jacfwd`/`jax.jacrev` (derivatives of the root by
    implicit differentiation). Out-of-range tube parameters inside `jit` give
    `RESULTS.invalid_parameters` and NaN outputs.
    """
    rotation, translation = check_actuation("solve", robot, rotation, translation)
    dtype = jnp.result_type(float)
    # Arrays, never lists (which a jit would treat as static and compile per value).
    rotation, translation = _as_array(rotation, dtype), _as_array(translation, dtype)
    loads = make_loads("solve", robot, tip_force, tip_moment, gravity, dtype)
    check_guess("solve", robot, initial_guess, loads is not None)
    check_branch("solve", branch)
    guess = unknowns_from_guess(robot, initial_guess, loads is not None, dtype)
    rtol = default_tolerance(dtype) if rtol is None else float(rtol)
    atol = default_tolerance(dtype) if atol is None else float(atol)
    solution = _solve(
        robot,
        rotation,
        translation,
        loads,
        guess,
        integrator,
        rtol,
        atol,
        int(max_steps),
        branch,
        static_substeps(integrator, robot),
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
    # `converged` is read only where the answer is unstable: `bool` of a JAX array costs
    # about 25 us, a read back as NumPy about 10 us (of a warm solve's 0.4 ms).
    if (
        stable is not None
        and np.ndim(stable) == 0
        and not stable
        and bool(_concrete(solution.converged))
    ):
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
