r"""Derivatives of the tip pose: with respect to the actuation ([`tip_jacobian`][]) and to
the tip wrench ([`compliance`][]).

The tip pose $(p, R)$ depends on some inputs $q$ directly (through the integration) and
through the shooting root $x(q)$, defined implicitly by $c(x, q) = 0$ (the tip conditions of
`_shooting`). By the implicit function theorem

$$\frac{dx}{dq} = -\Big(\frac{\partial c}{\partial x}\Big)^{-1}\frac{\partial c}{\partial q},$$

applied at the converged root of [`solve`][] (no Newton iterate is differentiated; this is
what `optimistix.ImplicitAdjoint` does for `jax.jacfwd(solve)`, done here directly so that
the solve's branch search and stability test carry no tangents). One integration of the
backbone from $(q, x)$, pushed forward in the directions of $(q, x)$, gives the partial
derivatives of the tip pose and of $c$ together; the chain rule then gives

$$J = \begin{bmatrix} dp/dq \\ \big(\tfrac{dR}{dq_j} R^\top\big)^\vee \end{bmatrix},$$

rows 0--2 the tip's linear and rows 3--5 its angular displacement per unit $q_j$, both in
world coordinates ($\dot R R^\top = \widehat{\omega}$; its antisymmetric part is read off,
$\dot R R^\top$ being skew only up to rounding).

- **Actuation** $q = (\alpha_1..\alpha_n, \beta_1..\beta_n)$: the $6\times 2n$ tip Jacobian.
- **Tip wrench** $q = (f, l)$, world frame: the $6\times6$ compliance
  $C = \partial(p, \theta)/\partial(f, l)$ (m/N, m/(N m), rad/N, rad/(N m)), the matrix of
  deflection-based force sensing and stiffness-aware control. Its force-force block is
  symmetric (a dead tip force is conservative); the moment columns are those of a dead
  moment, which has no potential, so the matrix as a whole need not be.
"""

import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit, one_kernel
from ._custom_types import Array, ArrayLike, Float
from ._integrator import AbstractIntegrator, FixedSteps
from ._loads import Loads, make_loads
from ._precurvature import _concrete
from ._robot import Robot
from ._shooting import conditions, shoot, stacked_sections
from ._solution import RESULTS, ConvergenceError, Solution
from ._solve import check_actuation, check_guess, solve, unknowns_from_guess
from ._vector_field import Field


def _vee_of_skew_part(W: Float[Array, "3 3 k"]) -> Float[Array, "3 k"]:
    return 0.5 * jnp.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def _problem(robot, rotation, translation, loads):
    """The field, actuator rotations and sections of one actuation (sorting the cut points:
    computed outside the one kernel of the pass, see `implicit_pose_derivatives`)."""
    field = Field(robot, translation, loads)
    return field, rotation, stacked_sections(robot, translation, loads)


def _tip_pose_and_conditions(problem, integrator, x):
    """Tip position, rotation and the tip conditions for unknowns `x`, one integration."""
    field, rotation, secs = problem
    substeps = jax.lax.stop_gradient(integrator.substeps(field.robot))
    end = shoot(field, rotation, x, secs, integrator, substeps, kinematics=True).end
    # F R_z(psi_1) column by column: a matrix product could not be part of the pass's one
    # kernel (`_compile.one_kernel`).
    F, c, s = end.frame, jnp.cos(end.twist[0]), jnp.sin(end.twist[0])
    R = jnp.stack([c * F[:, 0] + s * F[:, 1], c * F[:, 1] - s * F[:, 0], F[:, 2]], axis=1)
    return end.position, R, conditions(field, end)


def implicit_pose_derivatives(integrator, build, q, x):
    """The derivatives $dp/dq$ `(3, m)` and $dR/dq$ `(3, 3, m)` of the tip pose at the root
    `x` of the tip conditions, where `build(q)` gives `(robot, rotation, translation,
    loads)`: one integration from $(q, x)$ pushed forward in all $m + \\dim x$ directions,
    then the chain rule with $dx/dq = -c_x^{-1} c_q$ (see the module docstring).

    The problem (field and sections) and its derivatives come first; the pass with its
    tangents is then one kernel (`_compile.one_kernel`; the sections' sort could not be
    part of it)."""
    m = q.shape[0]
    z = jnp.concatenate([q, x])
    directions = jnp.eye(z.shape[0], dtype=z.dtype)
    setup = lambda z: _problem(*build(z[:m]))  # noqa: E731
    problem, d_problem = jax.vmap(lambda e: jax.jvp(setup, (z,), (e,)), out_axes=(None, 0))(
        directions
    )

    def pushed(problem, d_problem, z):
        def along(dp, e):
            run = lambda pr, z: _tip_pose_and_conditions(pr, integrator, z[m:])  # noqa: E731
            return jax.jvp(run, (problem, z), (dp, e))[1]

        return jax.vmap(along, out_axes=-1)(d_problem, directions)

    dp, dR, dc = one_kernel(pushed, problem, d_problem, z)
    dx = -jnp.linalg.solve(dc[:, m:], dc[:, :m])
    return dp[:, :m] + dp[:, m:] @ dx, dR[..., :m] + dR[..., m:] @ dx


def _implicit_pose_jacobian(robot, integrator, build, q, x, tip_rotation):
    """$J = d(p, \\theta)/dq$ at the root `x`, where `build(q)` gives `(rotation,
    translation, loads)`."""
    dp, dR = implicit_pose_derivatives(integrator, lambda q: (robot, *build(q)), q, x)
    omega = _vee_of_skew_part(jnp.einsum("ijk,lj->ilk", dR, tip_rotation))
    return jnp.concatenate([dp, omega], axis=0)


@jit
def jacobian_and_solution(
    robot, rotation, translation, guess, options: dict, loads: Loads | None = None
) -> tuple[Float[Array, "6 actuations"], Solution]:
    """The pose Jacobian with respect to the actuation and the solution at one actuation;
    `options` go to `solve`.

    The solve itself is not differentiated (that would also push tangents through its
    branch search and stability test); the implicit function theorem is applied to the
    converged root directly. The Jacobian is NaN wherever the solve did not converge.
    """
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    sol = _solve_with(robot, rotation, translation, loads, guess, options)
    integrator = options["integrator"]
    n = robot.num_tubes
    # No stop_gradient: differentiating J itself (with respect to the design or the
    # actuation) stays exact, since x carries the solve's implicit derivatives.
    x = jnp.where(sol.converged, unknowns_from_guess(robot, sol, loads is not None, dtype), 0.0)
    q = jnp.concatenate([rotation, translation])
    J = _implicit_pose_jacobian(
        robot, integrator, lambda q: (q[:n], q[n:], loads), q, x, sol.tip_rotation
    )
    return jnp.where(sol.converged, J, jnp.nan), sol


def _solve_with(robot, rotation, translation, loads, guess, options):
    kwargs = {}
    if loads is not None:
        kwargs = dict(tip_force=loads.tip_force, tip_moment=loads.tip_moment, gravity=loads.gravity)
    return solve(
        robot, rotation, translation, initial_guess=guess, throw=False, **kwargs, **options
    )


def _resolve(caller, robot, rotation, translation, initial_guess, tip_force, tip_moment, gravity):
    if translation is None and isinstance(robot, Robot):
        translation = jnp.zeros((robot.num_tubes,))
    check_actuation(caller, robot, rotation, translation)
    dtype = jnp.result_type(float)
    loads = make_loads(caller, robot, tip_force, tip_moment, gravity, dtype)
    check_guess(caller, robot, initial_guess, loads is not None)
    return translation, loads


def _raise_unless_converged(caller, out, solution):
    ok = _concrete(solution.converged)
    if ok is None:
        return solution.result.error_if(out, ~solution.converged)
    if not np.all(ok):
        raise ConvergenceError(
            f"{caller}: no equilibrium found: {RESULTS[solution.result]} Try another "
            "`initial_guess` or a larger `max_steps`, or throw=False to get NaN instead."
        )
    return out


def tip_jacobian(
    robot,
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
    return_solution: bool = False,
    throw: bool = False,
    **solve_options,
):
    r"""The $6 \times 2n$ pose Jacobian of the tip with respect to the actuation.

    $J = [\,dp/dq;\ \omega\,]$ with $q = (\alpha, \beta)$: rows 0--2 the tip's linear
    velocity $dp/dq_j$ (m/rad for rotations, m/m for translations), rows 3--5 its angular
    velocity $\omega_j = (dR/dq_j\,R^\top)^\vee$, both in world coordinates; columns
    $0..n-1$ the base rotations $\alpha_i$, $n..2n-1$ the translations $\beta_i$, innermost
    tube first. Computed by implicit differentiation through the Newton root (not finite
    differences), in forward mode.

    **Arguments:** as for [`solve`][] (loads included), plus

    - `return_solution`: also return the [`Solution`][] at this actuation (computed in the
      same pass, at no extra cost).
    - `throw`: raise [`ConvergenceError`][] if no equilibrium is found. Default `False`:
      a failed solve gives an all-NaN Jacobian, and `solution.converged` says so.
    - `**solve_options`: any other keyword of [`solve`][] (e.g. `branch`).

    **Returns:** `J` of shape `(6, 2n)`, or `(J, solution)` if `return_solution`.

    Works under `jax.jit` and `jax.vmap` (over actuations or robots of one structure).
    """
    translation, loads = _resolve(
        "tip_jacobian", robot, rotation, translation, initial_guess, tip_force, tip_moment, gravity
    )
    options = dict(
        integrator=integrator, rtol=rtol, atol=atol, max_steps=int(max_steps), **solve_options
    )
    J, solution = jacobian_and_solution(robot, rotation, translation, initial_guess, options, loads)
    if throw:
        J, solution = _raise_unless_converged("tip_jacobian", (J, solution), solution)
    return (J, solution) if return_solution else J


@jit
def _compliance(robot, rotation, translation, loads, guess, options):
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    sol = _solve_with(robot, rotation, translation, loads, guess, options)
    x = jnp.where(sol.converged, unknowns_from_guess(robot, sol, True, dtype), 0.0)
    wrench = jnp.concatenate([loads.tip_force, loads.tip_moment])

    def build(w):
        return (
            rotation,
            translation,
            Loads(tip_force=w[:3], tip_moment=w[3:], gravity=loads.gravity),
        )

    C = _implicit_pose_jacobian(robot, options["integrator"], build, wrench, x, sol.tip_rotation)
    return jnp.where(sol.converged, C, jnp.nan), sol


def compliance(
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
    return_solution: bool = False,
    throw: bool = False,
    **solve_options,
):
    r"""The $6\times6$ compliance of the tip: $C = \partial(p, \theta)/\partial(f, l)$.

    Rows: the tip position (m) and the rotation vector of the tip frame (rad), world
    frame; columns: the tip force (N) and the tip moment (N m), world frame. So a small
    extra wrench $(\delta f, \delta l)$ moves the tip by $C_{pf}\,\delta f + C_{pl}\,
    \delta l$ and turns it by $C_{\theta f}\,\delta f + C_{\theta l}\,\delta l$. Evaluated at
    the equilibrium under the given loads (default: none), by implicit differentiation
    through the root (one forward-mode pass, no finite differences).

    **Arguments:** as for [`solve`][], plus `return_solution` and `throw` as for
    [`tip_jacobian`][].

    **Returns:** `C` of shape `(6, 6)`, or `(C, solution)`.

    Works under `jax.jit` and `jax.vmap`.
    """
    translation, loads = _resolve(
        "compliance", robot, rotation, translation, initial_guess, tip_force, tip_moment, gravity
    )
    # The derivative is with respect to the whole tip wrench, so both of its parts are
    # given loads (zero where the caller gave none); gravity only if it was given.
    zero = jnp.zeros(3, jnp.result_type(float))
    if loads is None:
        loads = Loads(tip_force=zero, tip_moment=zero)
    loads = Loads(
        tip_force=zero if loads.tip_force is None else loads.tip_force,
        tip_moment=zero if loads.tip_moment is None else loads.tip_moment,
        gravity=loads.gravity,
    )
    options = dict(
        integrator=integrator, rtol=rtol, atol=atol, max_steps=int(max_steps), **solve_options
    )
    C, solution = _compliance(robot, rotation, translation, loads, initial_guess, options)
    if throw:
        C, solution = _raise_unless_converged("compliance", (C, solution), solution)
    return (C, solution) if return_solution else C
