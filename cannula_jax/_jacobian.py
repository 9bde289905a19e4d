r"""The tip's pose Jacobian with respect to the actuation.

Write the actuation as $q = (\alpha_1, \dots, \alpha_n, \beta_1, \dots, \beta_n)$. The tip
pose $(p, R)$ depends on $q$ directly (through the integration) and through the shooting
root $\zeta(q)$, defined implicitly by $r(\zeta, q) = 0$ (the tube-end torsional moments,
see `_shooting`). By the implicit function theorem

$$\frac{d\zeta}{dq} = -\Big(\frac{\partial r}{\partial \zeta}\Big)^{-1}
\frac{\partial r}{\partial q},$$

applied at the converged root of [`solve`][] (no Newton iterate is differentiated; this is
what `optimistix.ImplicitAdjoint` does for `jax.jacfwd(solve)`, done here directly so that
the solve's branch search and stability test carry no tangents). One integration of the
backbone from $(q, \zeta)$, pushed forward in the $3n$ directions of $(q, \zeta)$, gives
the partial derivatives of the tip pose and of $r$ together; the chain rule then gives

$$J = \begin{bmatrix} dp/dq \\ \big(\tfrac{dR}{dq_j} R^\top\big)^\vee \end{bmatrix}
\in \mathbb{R}^{6 \times 2n},$$

rows 0--2 the tip's linear velocity and rows 3--5 its angular velocity, both in world
coordinates ($\dot R R^\top = \widehat{\omega}$); columns $0..n-1$ the rotations and $n..2n-1$
the translations, innermost tube first. $\dot R R^\top$ is skew only up to rounding, so its
antisymmetric part is read off.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Float
from ._integrator import AbstractIntegrator, FixedSteps, integrate
from ._precurvature import _concrete
from ._robot import Robot
from ._shooting import base_twist, stacked_sections
from ._solution import RESULTS, ConvergenceError, Solution
from ._solve import check_actuation, solve
from ._vector_field import FullState, full_field, rotation_z


def _vee_of_skew_part(W: Float[Array, "3 3 k"]) -> Float[Array, "3 k"]:
    return 0.5 * jnp.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def _tip_pose_and_residual(robot, integrator, q, zeta):
    """Tip position, rotation and the shooting residual (tube-end moments / GJ) for
    actuation `q` and base twist rates `zeta`, from one integration of the backbone."""
    n = robot.num_tubes
    rotation, translation = q[:n], q[n:]
    secs = stacked_sections(robot, translation)
    psi0 = base_twist(robot, rotation, translation, zeta)
    GJ = robot.torsional_stiffness
    y0 = FullState(
        twist=psi0,
        cos=jnp.cos(psi0),
        sin=jnp.sin(psi0),
        torque=GJ * zeta,
        position=jnp.zeros(3, q.dtype),
        rotation=rotation_z(psi0[0]),
        energy=jnp.zeros((), q.dtype),
    )
    y1, _ = integrate(
        integrator, full_field, y0, secs, lambda sec: (robot, translation, sec), save=False
    )
    return y1.position, y1.rotation, y1.torque / GJ


@eqx.filter_jit
def jacobian_and_solution(
    robot, rotation, translation, guess, options: dict
) -> tuple[Float[Array, "6 actuations"], Solution]:
    """The pose Jacobian and the solution at one actuation; `options` go to `solve`
    (with the integrator already resolved for the robot, outside any trace).

    The solve itself is not differentiated (that would also push tangents through its
    branch search and stability test); the implicit function theorem is applied to the
    converged root directly. The Jacobian is NaN wherever the solve did not converge.
    """
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    sol = solve(robot, rotation, translation, initial_guess=guess, throw=False, **options)
    integrator = options["integrator"]
    # No stop_gradient: differentiating J itself (with respect to the design or the
    # actuation) stays exact, since zeta carries the solve's implicit derivatives.
    q = jnp.concatenate([rotation, translation])
    zeta = jnp.where(sol.converged, sol.base_twist_rate, 0.0)
    # One forward-mode pass in the 3n directions of (q, zeta) gives the partial
    # derivatives of the tip pose and of the residual; then d zeta/dq = -r_zeta^{-1} r_q
    # at the root, and the chain rule.
    m = q.shape[0]
    x = jnp.concatenate([q, zeta])
    dp, dR, dr = jax.jacfwd(lambda x: _tip_pose_and_residual(robot, integrator, x[:m], x[m:]))(x)
    dzeta = -jnp.linalg.solve(dr[:, m:], dr[:, :m])
    dp = dp[:, :m] + dp[:, m:] @ dzeta
    dR = dR[..., :m] + dR[..., m:] @ dzeta
    omega = _vee_of_skew_part(jnp.einsum("ijk,lj->ilk", dR, sol.tip_rotation))
    J = jnp.concatenate([dp, omega], axis=0)
    return jnp.where(sol.converged, J, jnp.nan), sol


def tip_jacobian(
    robot,
    rotation: ArrayLike,
    translation: ArrayLike | None = None,
    *,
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
    differences), in forward mode ($2n$ tangents).

    **Arguments:** as for [`solve`][], plus

    - `return_solution`: also return the [`Solution`][] at this actuation (computed in the
      same pass, at no extra cost).
    - `throw`: raise [`ConvergenceError`][] if no equilibrium is found. Default `False`:
      a failed solve gives an all-NaN Jacobian, and `solution.converged` says so.
    - `**solve_options`: any other keyword of [`solve`][] (e.g. `branch`).

    **Returns:** `J` of shape `(6, 2n)`, or `(J, solution)` if `return_solution`.

    Works under `jax.jit` and `jax.vmap` (over actuations or robots of one structure).
    """
    if translation is None and isinstance(robot, Robot):
        translation = jnp.zeros((robot.num_tubes,))
    _validate(robot, rotation, translation, initial_guess)
    if isinstance(initial_guess, Solution):
        initial_guess = initial_guess.base_twist_rate
    if isinstance(integrator, FixedSteps):
        # Resolve the step count here: inside the compiled function the robot is traced.
        integrator = integrator.for_robot(robot)
    options = dict(
        integrator=integrator, rtol=rtol, atol=atol, max_steps=int(max_steps), **solve_options
    )
    J, solution = jacobian_and_solution(robot, rotation, translation, initial_guess, options)
    if throw:
        ok = _concrete(solution.converged)
        if ok is None:
            J, solution = solution.result.error_if((J, solution), ~solution.converged)
        elif not np.all(ok):
            raise ConvergenceError(
                f"tip_jacobian: no equilibrium found: {RESULTS[solution.result]} Try another "
                "`initial_guess` or a larger `max_steps`, or throw=False to get NaN instead."
            )
    return (J, solution) if return_solution else J


def _validate(robot, rotation, translation, initial_guess) -> None:
    """The boundary checks of `solve`, without solving."""
    check_actuation("tip_jacobian", robot, rotation, translation)
    n = robot.num_tubes
    if isinstance(initial_guess, Solution):
        initial_guess = initial_guess.base_twist_rate
    if initial_guess is not None and jnp.shape(initial_guess) != (n,):
        raise ValueError(
            f"tip_jacobian: `initial_guess` must be a Solution or have shape ({n},); got "
            f"shape {jnp.shape(initial_guess)}."
        )
