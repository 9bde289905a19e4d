r"""Deflection-based force sensing: the tip wrench that best explains a measured tip pose.

After Rucker & Webster, "Deflection-based force sensing for continuum robots: a
probabilistic approach" (IROS 2011), on the loaded model of `_loads` (Rucker, Jones &
Webster 2010).

**Measurement model.** The unknown is the tip wrench $w = (f, l)$ (world frame, N and
N m), or the force $f$ alone with the moment held at zero. A measured tip position $z_p$
(and optionally a measured tip frame $R_z$) is the model's tip plus Gaussian noise,

$$z_p = p(w) + \varepsilon_p, \qquad R_z = \exp(\widehat{\varepsilon_\theta})\,R(w),
\qquad \varepsilon = (\varepsilon_p, \varepsilon_\theta) \sim \mathcal N(0, \Sigma),$$

the orientation noise a rotation vector in the world frame (rad). The residual, model
minus measurement, is

$$r(w) = \begin{bmatrix} p(w) - z_p \\ \log\!\big(R(w) R_z^\top\big)^\vee \end{bmatrix}$$

(the orientation rows only when $R_z$ is given). The prior on the wrench is Gaussian,
$w \sim \mathcal N(\mu, P)$ (default $\mu = 0$ and a weak $P$). The estimate is the maximum
a posteriori wrench,

$$\hat w = \arg\min_w\ \Phi(w), \qquad \Phi(w) = \tfrac12\, r^\top \Sigma^{-1} r +
\tfrac12\,(w - \mu)^\top P^{-1} (w - \mu).$$

**Observability.** A tip position alone gives 3 equations: it determines the force (the
$3\times3$ position-force block of the compliance is invertible) but not force and moment
together: a tip moment moves the tip too, so positions alone cannot tell a moment from a
force. Estimating all six from positions leaves three directions of $w$ to the prior
(on the null space of $J$ the posterior precision is exactly the prior's). Hence the
default: the force only, moment held at zero, unless the tip orientation is measured (6
equations for 6 unknowns) or `estimate_moment` is asked for.

**Method.** Levenberg--Marquardt on the whitened problem: with $\Sigma = LL^\top$ and
$P = MM^\top$, $\Phi = \tfrac12\|b(w)\|^2$ with $b = (L^{-1}r,\ M^{-1}(w - \mu))$, whose
Jacobian is $A = (L^{-1}J,\ M^{-1})$. The measurement Jacobian $J = dr/dw$ is the
compliance of [`compliance`][] (exact, by implicit differentiation through the shooting
root): the position rows $C_{pw}$, the orientation rows $J_l^{-1}(r_\theta)\,C_{\theta w}$
($J_l$ the left Jacobian of $SO(3)$, because $\log(\exp(\widehat\omega)X)^\vee = \log(X)^\vee
+ J_l^{-1}\omega + O(\omega^2)$). A step solves

$$\min_\delta\ \|A\delta + b\|^2 + \lambda\,\|\mathrm{diag}(A^\top A)^{1/2}\delta\|^2$$

by QR (never the normal equations: with positions alone and the moment estimated,
$A^\top A$ spans many orders of magnitude). It starts as Gauss--Newton ($\lambda = 0$);
a trial is solved warm-started from the current equilibrium (`branch="nearest"`, a
continuation in the load) and accepted if it converged, is stable and lowers $\Phi$
($\lambda \leftarrow \lambda/3$), else $\lambda \leftarrow \max(4\lambda, 10^{-3})$. The
iteration stops when the Newton decrement $\nu = \|Q^\top b\|$ (the undamped step's length
in posterior standard deviations, $\nu^2 = \delta^\top H\delta$, $H = A^\top A$) is at most
`tolerance`; it has stalled when $\lambda$ exceeds $10^8$. Everything is one
`lax.while_loop`, so it jits and vmaps, and one compiled program serves every setting
(orientation measured or not, moment estimated or not; see `_estimate`).

**Uncertainty.** The Laplace (Gauss--Newton) posterior covariance at $\hat w$,

$$\mathrm{Cov}(\hat w) = H^{-1} = \big(J^\top\Sigma^{-1}J + P^{-1}\big)^{-1} = (R^\top R)^{-1},$$

$R$ the triangular factor of $A$. For small noise it is also the spread of $\hat w$ over
repeated measurements (exactly $H^{-1} - H^{-1}P^{-1}H^{-1}$ to first order, which the
weak default prior makes indistinguishable from $H^{-1}$).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._custom_types import Array, ArrayLike, BoolScalar, Float, IntScalar, Scalar
from ._ik import _rotation_vector
from ._integrator import AbstractIntegrator, FixedSteps
from ._jacobian import _compliance
from ._loads import Loads, make_loads
from ._robot import Robot
from ._solution import Solution
from ._solve import check_actuation, check_guess, solve

#: The default prior: standard deviations of the tip force (N) and moment (N m).
DEFAULT_PRIOR = (1.0, 0.01)


class FORCE_RESULTS(eqx.Enumeration):  # noqa: N801  (named like optimistix's RESULTS)
    """Status codes of [`estimate_tip_force`][] (`ForceEstimate.status`)."""

    successful = (
        "The estimate is a stationary point of the posterior: the Newton decrement is "
        "within the tolerance."
    )
    max_iterations_reached = (
        "The iteration cap was reached before the Newton decrement came within the "
        "tolerance; the wrench returned is the last accepted iterate. Try a larger "
        "`max_iterations`."
    )
    stalled = (
        "No step lowered the objective any more (the damping grew past 1e8) before the "
        "Newton decrement came within the tolerance: the measurement is likely beyond what "
        "the model can explain at a stable equilibrium, or the tolerance is below the "
        "model's numerical precision. The wrench returned is the last accepted iterate."
    )
    no_initial_equilibrium = (
        "No stable equilibrium was found at the starting wrench (the prior mean, or the "
        "previous estimate's), so there was nothing to iterate from: all outputs are NaN. "
        "Check the actuation, or give another `initial_guess`."
    )


class ForceEstimate(eqx.Module):
    r"""What [`estimate_tip_force`][] returns. Batched under `jax.vmap` (every field gains
    a leading axis).

    **Attributes:**

    - `tip_force`: `(3,)` the estimated tip force $\hat f$, N, world frame.
    - `tip_moment`: `(3,)` the estimated tip moment, N m (zeros when the moment was held
      at zero, i.e. not estimated).
    - `covariance`: `(k, k)` the posterior covariance $(J^\top\Sigma^{-1}J + P^{-1})^{-1}$
      of the estimated components, $k = 3$ (force, N^2) or $k = 6$ (force then moment;
      N^2, N^2 m, N^2 m^2).
    - `standard_deviation`: `(k,)` the square roots of its diagonal.
    - `residual`: `(3,)` or `(6,)` model minus measurement at the estimate: the tip
      position (m), then $\log(R(\hat w)R_z^\top)^\vee$ (rad) when an orientation was
      measured.
    - `solution`: the loaded equilibrium ([`Solution`][]) at the estimate.
    - `converged`: bool, `status == FORCE_RESULTS.successful`.
    - `status`: a [`FORCE_RESULTS`][] code (`message` gives its text).
    - `num_iterations`: Levenberg--Marquardt trials (each a warm-started solve with its
      compliance), not counting the evaluation at the start.
    """

    tip_force: Float[Array, " 3"]
    tip_moment: Float[Array, " 3"]
    covariance: Float[Array, "k k"]
    standard_deviation: Float[Array, " k"]
    residual: Float[Array, " rows"]
    solution: Solution
    converged: BoolScalar
    status: FORCE_RESULTS
    num_iterations: IntScalar

    @property
    def force_covariance(self) -> Float[Array, "*batch 3 3"]:
        """The `(3, 3)` force block of `covariance`, N^2."""
        return self.covariance[..., :3, :3]

    @property
    def message(self) -> str:
        """The status as text (for an unbatched estimate)."""
        return FORCE_RESULTS[self.status]


def _hat(v):
    zero = jnp.zeros((), v.dtype)
    return jnp.stack(
        [
            jnp.stack([zero, -v[2], v[1]]),
            jnp.stack([v[2], zero, -v[0]]),
            jnp.stack([-v[1], v[0], zero]),
        ]
    )


def _left_jacobian_inverse(phi: Float[Array, " 3"]) -> Float[Array, "3 3"]:
    r"""$J_l^{-1}(\phi) = I - \tfrac12\widehat\phi + \big(\tfrac1{\theta^2} -
    \tfrac{1 + \cos\theta}{2\theta\sin\theta}\big)\widehat\phi^2$, $\theta = \|\phi\|$."""
    theta2 = jnp.sum(phi**2)
    small = theta2 < 1e-8
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    exact = 1.0 / theta**2 - (1.0 + jnp.cos(theta)) / (2.0 * theta * jnp.sin(theta))
    # The series 1/12 + theta^2/720 where the closed form loses its digits to cancellation.
    c = jnp.where(small, 1.0 / 12.0 + theta2 / 720.0, exact)
    K = _hat(phi)
    return jnp.eye(3, dtype=phi.dtype) - 0.5 * K + c * (K @ K)


class _Carry(eqx.Module):
    iteration: IntScalar  # trials so far (not counting the evaluation at the start)
    started: BoolScalar  # the start has been evaluated
    w: Array
    solution: Solution
    A: Array  # whitened Jacobian of b at w
    b: Array  # whitened residual and prior term at w
    cost: Scalar
    damping: Scalar
    done: BoolScalar
    stalled: BoolScalar
    failed: BoolScalar


def _qr_step(A, b, damping):
    r"""The damped least-squares step $\arg\min \|A\delta + b\|^2 + \lambda
    \|\mathrm{diag}(A^\top A)^{1/2}\delta\|^2$, by QR."""
    k = A.shape[1]
    scale = jnp.sqrt(jnp.sum(A**2, axis=0))
    A_damped = jnp.concatenate([A, jnp.diag(jnp.sqrt(damping) * scale)])
    b_damped = jnp.concatenate([b, jnp.zeros(k, b.dtype)])
    Q, R = jnp.linalg.qr(A_damped)
    return -jax.scipy.linalg.solve_triangular(R, Q.T @ b_damped, lower=False)


def _decrement_and_covariance(A, b):
    r"""The Newton decrement $\|Q^\top b\|$ and $(A^\top A)^{-1} = R^{-1}R^{-\top}$."""
    Q, R = jnp.linalg.qr(A)
    decrement = jnp.linalg.norm(Q.T @ b)
    R_inv = jax.scipy.linalg.solve_triangular(R, jnp.eye(R.shape[0], dtype=R.dtype), lower=False)
    return decrement, R_inv @ R_inv.T


class _Raw(eqx.Module):
    """The estimator's output before the unused rows and components are cut off."""

    wrench: Float[Array, " 6"]
    covariance: Float[Array, "6 6"]
    residual: Float[Array, " 6"]
    solution: Solution
    status: FORCE_RESULTS
    num_iterations: IntScalar


@jit
def _estimate(
    robot,
    rotation,
    translation,
    measured_position,
    measured_rotation,
    orientation_measured,
    active,
    noise_covariance,
    prior_mean,
    prior_covariance,
    gravity,
    start_wrench,
    start: Solution,
    tolerance,
    max_iterations,
    options: dict,
) -> _Raw:
    """The estimator for every setting at once, so that a robot structure compiles one
    program whether the orientation is measured or not and the moment estimated or not.

    Always six residual rows and six wrench components: an orientation that is not
    measured has zero weight (`orientation_measured` False; a placeholder rotation), and
    a component that is not estimated (`active` 0) has a zero column and a unit row with
    a zero right-hand side, so its step is exactly zero and it stays at its prior mean
    (zero). The covariance's inactive block is then the identity, decoupled from the
    active one, whose inverse is exactly that of the reduced problem. `noise_covariance`
    and `prior_covariance` are block-diagonal across measured/unmeasured rows and
    active/inactive components (the caller builds them so).
    """
    dtype = jnp.result_type(float)
    L = jnp.linalg.cholesky(noise_covariance)
    M = jnp.linalg.cholesky(prior_covariance)
    M_inv = jax.scipy.linalg.solve_triangular(M, jnp.eye(6, dtype=dtype), lower=True)
    row_weight = jnp.concatenate(
        [jnp.ones(3, dtype), jnp.full((3,), orientation_measured.astype(dtype))]
    )
    inactive = jnp.diag(1.0 - active)

    def loads_of(w):
        return Loads(tip_force=w[:3], tip_moment=w[3:], gravity=gravity)

    def residual_of(sol):
        # Not `weight * log(...)`: the placeholder can be half a turn from the tip,
        # where the logarithm's Jacobian is infinite, and 0 * inf is NaN.
        angle = jnp.where(
            orientation_measured,
            _rotation_vector(sol.tip_rotation @ measured_rotation.T),
            jnp.zeros(3, dtype),
        )
        return jnp.concatenate([sol.tip_position - measured_position, angle])

    def whitened(w, sol, C):
        r = residual_of(sol)
        J = jnp.concatenate([C[:3], _left_jacobian_inverse(r[3:]) @ C[3:]])
        white = lambda x: jax.scipy.linalg.solve_triangular(L, x, lower=True)  # noqa: E731
        A = jnp.concatenate([row_weight[:, None] * white(J), M_inv]) * active[None, :]
        A = jnp.concatenate([A, inactive])
        b = jnp.concatenate([row_weight * white(r), M_inv @ (w - prior_mean), jnp.zeros(6, dtype)])
        return A, b

    step_options = dict(
        integrator=options["integrator"],
        rtol=None,
        atol=None,
        max_steps=options["max_steps"],
        branch="nearest",
    )
    init = _Carry(
        iteration=jnp.zeros((), jnp.int32),
        started=jnp.zeros((), bool),
        w=start_wrench,
        solution=start,
        A=jnp.zeros((18, 6), dtype),
        b=jnp.zeros(18, dtype),
        cost=jnp.asarray(jnp.inf, dtype),
        damping=jnp.zeros((), dtype),
        done=jnp.zeros((), bool),
        stalled=jnp.zeros((), bool),
        failed=jnp.zeros((), bool),
    )

    def cond(c: _Carry):
        more = ~c.started | (c.iteration < max_iterations)
        return ~c.failed & ~c.done & ~c.stalled & more

    def body(c: _Carry):
        # The first pass only evaluates the start (so that the loop holds the one
        # compiled solve-with-compliance); later passes take a step from the last
        # accepted iterate.
        step = active * _qr_step(c.A, c.b, c.damping)
        w_trial = jnp.where(c.started, c.w + step, c.w)
        C, sol_trial = _compliance(
            robot, rotation, translation, loads_of(w_trial), c.solution, step_options
        )
        A_trial, b_trial = whitened(w_trial, sol_trial, C)
        cost_trial = 0.5 * jnp.sum(b_trial**2)
        # A physical robot rests at a stable equilibrium: an unstable one explains nothing.
        good = sol_trial.converged & sol_trial.stable & jnp.all(jnp.isfinite(A_trial))
        accept = good & jnp.isfinite(cost_trial) & (cost_trial < c.cost)
        pick = lambda new, old: jax.tree.map(  # noqa: E731
            lambda a, b: jnp.where(accept, a, b), new, old
        )
        A, b = pick(A_trial, c.A), pick(b_trial, c.b)
        decrement, _ = _decrement_and_covariance(A, b)
        damping = jnp.where(
            accept,
            jnp.where(c.damping < 1e-6, 0.0, c.damping / 3),
            jnp.maximum(4 * c.damping, 1e-3),
        )
        return _Carry(
            iteration=c.iteration + c.started.astype(jnp.int32),
            started=jnp.ones((), bool),
            w=pick(w_trial, c.w),
            solution=pick(sol_trial, c.solution),
            A=A,
            b=b,
            cost=jnp.where(accept, cost_trial, c.cost),
            damping=jnp.where(c.started, damping, 0.0),
            done=accept & (decrement <= tolerance),
            stalled=c.started & (damping > 1e8),
            failed=~c.started & ~accept,
        )

    final = jax.lax.while_loop(cond, body, init)
    _, covariance = _decrement_and_covariance(final.A, final.b)
    status = FORCE_RESULTS.where(
        final.stalled, FORCE_RESULTS.stalled, FORCE_RESULTS.max_iterations_reached
    )
    status = FORCE_RESULTS.where(final.done, FORCE_RESULTS.successful, status)
    ok = final.started & ~final.failed
    status = FORCE_RESULTS.where(ok, status, FORCE_RESULTS.no_initial_equilibrium)
    nan_unless = lambda v: jnp.where(ok, v, jnp.nan)  # noqa: E731
    return _Raw(
        wrench=nan_unless(final.w),
        covariance=nan_unless(covariance),
        residual=nan_unless(residual_of(final.solution)),
        solution=final.solution,
        status=status,
        num_iterations=final.iteration,
    )


def _concrete_or_none(x):
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def _spread(caller, name, value, blocks, dtype) -> Array:
    """A covariance `(k, k)` from a scalar, a per-block tuple of scalars, a `(k,)` of
    standard deviations or a `(k, k)` covariance. `blocks` is a list of
    `(size, description)`."""
    k = sum(size for size, _ in blocks)
    if isinstance(value, tuple | list) and len(value) != k and all(np.ndim(v) == 0 for v in value):
        if len(value) != len(blocks):
            names = ", ".join(description for _, description in blocks)
            raise ValueError(
                f"{caller}: `{name}` given as a tuple of standard deviations must have one "
                f"entry per block ({names}), or one per component ({k}); got {len(value)}."
            )
        stds = jnp.concatenate(
            [jnp.full((size,), value[i], dtype) for i, (size, _) in enumerate(blocks)]
        )
        cov = jnp.diag(stds**2)
    elif np.ndim(value) == 0:
        if len(blocks) > 1:
            names = " and ".join(description for _, description in blocks)
            raise ValueError(
                f"{caller}: a scalar `{name}` is ambiguous here: it needs a standard deviation "
                f"for each of {names}. Give a tuple, e.g. {name}=(a, b), a ({k},) array of "
                f"standard deviations or a ({k}, {k}) covariance."
            )
        cov = jnp.eye(k, dtype=dtype) * jnp.asarray(value, dtype) ** 2
    elif np.shape(value) == (k,):
        cov = jnp.diag(jnp.asarray(value, dtype) ** 2)
    elif np.shape(value) == (k, k):
        cov = jnp.asarray(value, dtype)
    else:
        raise ValueError(
            f"{caller}: `{name}` must be a standard deviation, a ({k},) array of standard "
            f"deviations or a ({k}, {k}) covariance; got shape {np.shape(value)}."
        )
    if np.shape(value) != (k, k):
        stds = _concrete_or_none(value if not isinstance(value, tuple | list) else list(value))
        if stds is not None and not np.all(stds > 0):
            hint = (
                " A zero measurement noise is not a model: give the sensor's (small) "
                "standard deviation."
                if name == "noise"
                else ""
            )
            raise ValueError(
                f"{caller}: the standard deviations in `{name}` must be positive; got "
                f"{value}.{hint}"
            )
    concrete = _concrete_or_none(cov)
    if concrete is not None:
        if not np.all(np.isfinite(concrete)):
            raise ValueError(f"{caller}: `{name}` must be finite; got {concrete}.")
        if not np.allclose(concrete, concrete.T, rtol=1e-10, atol=0.0):
            raise ValueError(f"{caller}: the `{name}` covariance must be symmetric.")
        eigenvalues = np.linalg.eigvalsh(concrete)
        if not eigenvalues[0] > 0:
            raise ValueError(
                f"{caller}: `{name}` must be positive definite; its smallest eigenvalue is "
                f"{eigenvalues[0]:.3g}."
            )
    return cov


def _prior(caller, prior, k, dtype):
    blocks = [(3, "the force (N)")] + ([(3, "the moment (N m)")] if k == 6 else [])
    if prior is None:
        prior = DEFAULT_PRIOR
    mean = jnp.zeros(k, dtype)
    if (
        isinstance(prior, tuple | list)
        and len(prior) == 2
        and np.ndim(prior[0]) == 1
        and not all(np.ndim(v) == 0 for v in prior)
    ):
        mean, prior = prior
        if np.shape(mean) != (k,):
            what = "force and moment" if k == 6 else "force"
            raise ValueError(
                f"{caller}: the prior mean must have shape ({k},), the {what} being "
                f"estimated; got shape {np.shape(mean)}."
            )
        mean = jnp.asarray(mean, dtype)
    if k == 3 and isinstance(prior, tuple | list) and len(prior) == 2:
        # A (force, moment) pair when only the force is estimated: the moment entry is
        # unused, so that one prior serves either setting.
        if all(np.ndim(v) == 0 for v in prior):
            prior = prior[0]
    return mean, _spread(caller, "prior", prior, blocks, dtype)


def estimate_tip_force(
    robot: Robot,
    rotation: ArrayLike,
    translation: ArrayLike | None,
    measured_tip_position: Float[ArrayLike, " 3"],
    *,
    measured_tip_rotation: Float[ArrayLike, "3 3"] | None = None,
    noise,
    prior=None,
    estimate_moment: bool | None = None,
    gravity: ArrayLike | None = None,
    initial_guess: ForceEstimate | Solution | None = None,
    tolerance: float = 1e-6,
    max_iterations: int = 20,
    integrator: AbstractIntegrator = FixedSteps(),
    max_steps: int = 40,
) -> ForceEstimate:
    r"""The tip force (and moment) that best explains a measured tip deflection.

    A maximum a posteriori estimate on the loaded model: $\hat w = \arg\min\ \tfrac12
    r^\top\Sigma^{-1}r + \tfrac12(w - \mu)^\top P^{-1}(w - \mu)$, $r$ the model's tip minus
    the measured one, by Levenberg--Marquardt with the exact compliance Jacobian, each
    step warm-started from the previous equilibrium; see `cannula_jax._force` for the
    equations. After Rucker & Webster (IROS 2011).

    **Arguments:**

    - `robot`, `rotation`, `translation`: the robot and its actuation (as for
      [`solve`][]; `translation=None` is all zero).
    - `measured_tip_position`: `(3,)` m, world frame.
    - `measured_tip_rotation`: optional `(3, 3)` measured tip frame (body axes as
      columns). With it, the tip orientation is fitted too and the moment is estimated
      by default.
    - `noise`: the measurement noise: a standard deviation of each position coordinate
      (m); with an orientation, a pair `(sigma_position_m, sigma_orientation_rad)`; or a
      `(3,)`/`(6,)` array of standard deviations, or a `(3, 3)`/`(6, 6)` covariance
      (position first, then the orientation's rotation vector, world frame). Required:
      the covariance of the estimate scales with it.
    - `prior`: the Gaussian prior on the wrench: standard deviations `(sigma_force_N,
      sigma_moment_Nm)` (a scalar is enough when only the force is estimated), a `(k,)`
      array of standard deviations or a `(k, k)` covariance, each optionally as
      `(mean, spread)` with a `(k,)` mean. Default: mean zero, 1 N and 0.01 N m, weak for
      the sub-newton loads these robots bear (it only regularises what the measurement
      does not determine).
    - `estimate_moment`: estimate the tip moment too ($k = 6$). Default: only when
      `measured_tip_rotation` is given; otherwise the force alone ($k = 3$) with the
      moment held at zero. From positions alone the moment is not observable: its
      estimate is then mostly the prior (see `cannula_jax._force`).
    - `gravity`: `(3,)` m/s^2, a known gravity load held fixed (tubes need densities).
    - `initial_guess`: where to start. A previous [`ForceEstimate`][] (tracking a
      stream of measurements, the actuation may have moved): the iteration starts at
      its wrench, its equilibrium continued to this actuation, so a small change takes a
      step or two (and no from-scratch solve). A [`Solution`][]: the first equilibrium
      (at the prior mean) is solved from it. Default: the prior mean, its equilibrium
      solved from scratch (the stable branch of lowest energy).
    - `tolerance`: stop when the Newton decrement (the remaining step, in posterior
      standard deviations) is at most this.
    - `max_iterations`: cap on the steps. `integrator`, `max_steps`: as for [`solve`][].

    **Returns:** a [`ForceEstimate`][]. Failures are values (`converged`, `status`);
    without an equilibrium to start from everything is NaN.

    Works under `jax.jit` and `jax.vmap`; for many measurements of one actuation,
    `jax.vmap(lambda z: cj.estimate_tip_force(robot, a, b, z, noise=s))(zs)` (the start
    equilibrium, which does not depend on `z`, is then solved once for the batch). Under
    `vmap` a batch runs until its slowest element stops.
    """
    caller = "estimate_tip_force"
    if translation is None and isinstance(robot, Robot):
        translation = jnp.zeros((robot.num_tubes,))
    rotation, translation = check_actuation(caller, robot, rotation, translation)
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    if np.shape(measured_tip_position) != (3,):
        raise ValueError(
            f"{caller}: `measured_tip_position` must have shape (3,) (m, world frame); got "
            f"shape {np.shape(measured_tip_position)}. Use jax.vmap for many measurements."
        )
    measured_tip_position = jnp.asarray(measured_tip_position, dtype)
    has_orientation = measured_tip_rotation is not None
    if has_orientation:
        if np.shape(measured_tip_rotation) != (3, 3):
            raise ValueError(
                f"{caller}: `measured_tip_rotation` must be a (3, 3) rotation matrix (body "
                f"axes as columns); got shape {np.shape(measured_tip_rotation)}."
            )
        measured_tip_rotation = jnp.asarray(measured_tip_rotation, dtype)
    if estimate_moment is None:
        estimate_moment = has_orientation
    k = 6 if estimate_moment else 3
    blocks = [(3, "the position (m)")] + ([(3, "the orientation (rad)")] if has_orientation else [])
    if noise is None:
        raise ValueError(
            f"{caller}: `noise` is required: the measurement's standard deviation (m) "
            "sets the covariance of the estimate."
        )
    noise_covariance = _spread(caller, "noise", noise, blocks, dtype)
    prior_mean, prior_covariance = _prior(caller, prior, k, dtype)
    if not float(tolerance) > 0:
        raise ValueError(f"{caller}: `tolerance` must be positive; got {tolerance}.")
    if int(max_iterations) < 0:
        raise ValueError(f"{caller}: `max_iterations` must be >= 0; got {max_iterations}.")
    # Validates gravity (shape; densities) as `solve` would; the wrench is filled in later.
    loads = make_loads(caller, robot, jnp.zeros(3, dtype), None, gravity, dtype)
    if initial_guess is not None and not isinstance(initial_guess, ForceEstimate | Solution):
        raise ValueError(
            f"{caller}: `initial_guess` must be a cj.ForceEstimate (a previous estimate) or "
            f"a cj.Solution; got {type(initial_guess).__name__}."
        )
    eye3 = jnp.eye(3, dtype=dtype)
    zero33 = jnp.zeros((3, 3), dtype)
    block = lambda a, b: jnp.block([[a, zero33], [zero33, b]])  # noqa: E731
    if k == 3:
        prior_mean = jnp.concatenate([prior_mean, jnp.zeros(3, dtype)])
        prior_covariance = block(prior_covariance, eye3)
    if not has_orientation:
        noise_covariance = block(noise_covariance, eye3)
        measured_tip_rotation = eye3  # a placeholder, weighted zero
    start_wrench = prior_mean
    if isinstance(initial_guess, ForceEstimate):
        if np.shape(initial_guess.tip_force) != (3,):
            raise ValueError(
                f"{caller}: `initial_guess` must be one estimate, not a batch of "
                f"{np.shape(initial_guess.tip_force)[:-1]}; under vmap, map over it too."
            )
        # Its wrench (the moment zeroed where it is not estimated now) and its loaded
        # equilibrium: the loop's first pass solves there, warm-started, at this
        # actuation (continuation, as along a motion), so no separate solve is needed. A
        # failed previous estimate is NaN and gives `no_initial_equilibrium`.
        start_wrench = jnp.concatenate([initial_guess.tip_force, initial_guess.tip_moment])
        start_wrench = start_wrench * jnp.asarray([1.0] * k + [0.0] * (6 - k), dtype)
        start = initial_guess.solution
    else:
        check_guess(caller, robot, initial_guess, True)
        # The equilibrium at the prior mean: from scratch, the stable branch of lowest
        # energy; from a guess, the equilibrium Newton reaches from it if that is stable.
        # Solved by `solve` itself, so that its compiled program is shared with the
        # user's loaded solves, and under vmap over measurements alone it is solved once
        # for the batch (it does not depend on them).
        start = solve(
            robot,
            rotation,
            translation,
            tip_force=start_wrench[:3],
            tip_moment=start_wrench[3:],
            gravity=gravity,
            initial_guess=initial_guess,
            integrator=integrator,
            max_steps=int(max_steps),
            throw=False,
        )
    raw = _estimate(
        robot,
        rotation,
        translation,
        measured_tip_position,
        measured_tip_rotation,
        jnp.asarray(has_orientation),
        jnp.asarray([1.0] * k + [0.0] * (6 - k), dtype),
        noise_covariance,
        prior_mean,
        prior_covariance,
        loads.gravity,
        start_wrench,
        start,
        # Arrays, not static numbers: another tolerance or cap does not compile again.
        jnp.asarray(float(tolerance), dtype),
        jnp.asarray(int(max_iterations), jnp.int32),
        dict(integrator=integrator, max_steps=int(max_steps)),
    )
    rows = 6 if has_orientation else 3
    covariance = raw.covariance[:k, :k]
    return ForceEstimate(
        tip_force=raw.wrench[:3],
        tip_moment=raw.wrench[3:],
        covariance=covariance,
        standard_deviation=jnp.sqrt(jnp.diagonal(covariance)),
        residual=raw.residual[:rows],
        solution=raw.solution,
        converged=raw.status == FORCE_RESULTS.successful,
        status=raw.status,
        num_iterations=raw.num_iterations,
    )
