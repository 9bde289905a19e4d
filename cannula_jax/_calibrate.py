r"""Calibration: fitting a robot's parameters to measured tip positions.

**Problem.** Given $m$ commanded actuations $(\alpha_j, \beta_j)$ and the tip positions
$y_j$ a tracker measured there (in its own frame), find the parameters $z$ (see
`_parameters`: precurvatures, moduli, actuator zeros, the tracked point, the
registration) minimising

$$c(z) = \tfrac12 \sum_j w_j \Big( \|y_j - \hat y_j(z)\|^2
+ \omega^2 \big\|\log\!\big(\hat R_j(z)^\top R_j\big)^\vee\big\|^2 \Big),$$

$$\hat y_j(z) = \bar y + \exp(\hat\phi) R_0\,\big(p_j(z) + Q_j(z)\,d - \bar p\big) + \delta,$$

with $p_j, Q_j$ the tip position and frame of the equilibrium at actuation
$(\alpha_j + \Delta\alpha, \beta_j + \Delta\beta)$, $d$ the tracked point in the tip frame,
$\hat R_j = \exp(\hat\phi) R_0 Q_j$, and the orientation term only where measured tip
orientations $R_j$ are given ($\omega$ in m/rad). $R_0$ and the centroids $\bar p, \bar y$
come from the closed-form registration of the initial model's tips onto the measurements
(`_registration.kabsch`), so that the fitted $(\phi, \delta)$ are small and nearly
uncorrelated with the rest; the registration returned is
$R = \exp(\hat\phi) R_0$, $t = \bar y + \delta - R\bar p$.

**Method.** Levenberg--Marquardt (`optimistix.LevenbergMarquardt`) on the residual vector
(in mm), all measurements at once (`vmap` over them). Its Jacobian is exact: the tip
poses' derivatives come from the implicit function theorem at each equilibrium, in one
forward-mode integration per measurement (as [`tip_jacobian`][]'s), and the rest of the map
by forward mode. The Jacobian is formed once per evaluation and handed to the solver as a
matrix (`_with_jacobian`), so that the damped steps it tries cost no further solves, and it
is at hand for the statistics at the end.

**Branches.** A robot past its snapping threshold has several equilibria at one actuation.
With `path=True` the measurements are taken as a commanded path, in order: each is solved
warm-started from the previous one (`branch="stable"`: the branch the robot followed, and a
snap where it folds), as a real robot moving slowly would. While the parameters move, each
measurement keeps its branch: every evaluation starts Newton from that measurement's
equilibrium at the last accepted iterate, with `branch="nearest"`. When the fit has
converged, the path is solved again with the fitted parameters; if some measurement then
lands on another branch (the snap moved with the parameters), the fit continues from there
(`max_branch_updates`).

**Statistics.** At the solution, with $J$ the Jacobian of the weighted residuals with
respect to $z$ and $\hat\sigma^2 = \|r\|^2 / (N - p)$ ($N$ residuals, $p$ parameters), the
covariance is $\hat\sigma^2 (J^\top J)^{-1}$ (Gauss--Newton), mapped to the physical values
by $dv/dz$. Directions of $z$ along which a unit change moves the predictions by less than
`identifiability_floor` (RMS over the residuals), or whose singular value of $J$ is below
`rcond` times the largest, are not identifiable from the data: the parameters involved are
reported as NaN, left at their initial values in the robot, and named in an
[`IdentifiabilityWarning`][].
"""

import time
import warnings
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._compile import jit
from ._custom_types import Array, ArrayLike, Float
from ._integrator import FixedSteps, static_substeps
from ._jacobian import implicit_pose_derivatives
from ._loads import make_loads
from ._parameters import Model, ParameterMap, build_model, parse_fit
from ._registration import Registration, kabsch, rotation_from_vector, rotation_vector
from ._robot import Robot
from ._solution import Solution
from ._solve import solve, unknowns_from_guess

#: Residuals are handed to the solver in mm, so that its tolerances read in mm.
_UNIT = 1e-3
#: Measurements solved per compiled call along a path (any count reuses one compilation).
CHUNK = 32
_CONTROLLED = ("initial_guess", "branch", "throw")
_LOAD_KEYWORDS = ("tip_force", "tip_moment", "gravity")


class IdentifiabilityWarning(UserWarning):
    """Some fitted parameters (or a combination of them) are not determined by the data."""


# --------------------------------------------------------------------------------------
# Solving the measurements


def _solve_keywords(options: dict, model: Model) -> dict:
    """The keywords for every `solve` call: the user's, plus the weight of a tip mass."""
    kwargs = dict(options)
    if model.tip_mass is not None:
        weight = model.tip_mass * jnp.asarray(kwargs["gravity"])
        kwargs["tip_force"] = weight + jnp.asarray(kwargs.get("tip_force", jnp.zeros(3)))
    return kwargs


def _solve_one(model: Model, a, b, guess, kwargs, branch: str = "stable") -> Solution:
    """The equilibrium at commanded actuation (a, b), offsets applied, from `guess`."""
    return solve(
        model.robot,
        a + model.rotation_offset,
        b + model.translation_offset,
        initial_guess=guess,
        throw=False,
        branch=branch,
        **kwargs,
    )


@jit
def _solve_chunk(model: Model, rotations, translations, carry, options):
    """Solve a chunk of measurements: along a path from `carry` (a Solution), or each on
    its own from the default start when `carry` is None."""
    kwargs = _solve_keywords(options, model)
    if carry is None:
        return jax.lax.map(
            lambda x: _solve_one(model, x[0], x[1], None, kwargs), (rotations, translations)
        )

    def step(previous, x):
        solution = _solve_one(model, x[0], x[1], previous, kwargs)
        return solution, solution

    return jax.lax.scan(step, carry, (rotations, translations))[1]


def _solution_of(model: Model, a, b, options) -> Solution:
    kwargs = _solve_keywords(options, model)
    return solve(model.robot, a, b, throw=False, branch="nearest", **kwargs)


def _no_solution(model: Model, rotation, translation, options) -> Solution:
    """A Solution of the right structure with NaN unknowns: as a warm start it makes
    `solve(..., branch="stable")` fall back to its own starts. The first measurement of a
    path is solved that way, by the same compiled scan as all the others (a start from the
    default guess would be a second compilation of the whole solve)."""
    struct = eqx.filter_eval_shape(_solution_of, model, rotation, translation, options)
    return jax.tree.map(
        lambda x: (
            jnp.full(x.shape, jnp.nan, x.dtype)
            if jnp.issubdtype(x.dtype, jnp.inexact)
            else jnp.zeros(x.shape, x.dtype)
        ),
        struct,
    )


def _take(tree, index):
    return jax.tree.map(lambda x: x[index], tree)


def _canonical(tree):
    """The same values as plain NumPy arrays. A compiled function is looked up by the
    types of its arguments, weak types and all: arrays that reach it from different places
    (a function's output, `jnp.full`, an index) must look alike, or it compiles again."""
    return jax.tree.map(lambda x: np.asarray(x) if isinstance(x, jax.Array) else x, tree)


def solve_measurements(
    model: Model, rotations, translations, options: dict, path: bool, carry=None
) -> Solution:
    """Equilibria at every measurement, in chunks of `CHUNK` (so that one compilation
    serves any number of measurements). With `path`, continued from `carry` (default:
    the first measurement from the solver's own starts)."""
    rotations = np.asarray(rotations)
    translations = np.asarray(translations)
    m = rotations.shape[0]
    padded = -(-m // CHUNK) * CHUNK
    # Padding repeats the last actuation: along a path, standing still is harmless.
    index = np.minimum(np.arange(padded), m - 1)
    rotations, translations = rotations[index], translations[index]
    dtype = jnp.result_type(float)
    if path and carry is None:
        carry = _no_solution(
            model, jnp.asarray(rotations[0], dtype), jnp.asarray(translations[0], dtype), options
        )
    pieces = []
    for start in range(0, padded, CHUNK):
        a = jnp.asarray(rotations[start : start + CHUNK], dtype)
        b = jnp.asarray(translations[start : start + CHUNK], dtype)
        out = _solve_chunk(_canonical(model), a, b, _canonical(carry) if path else None, options)
        if path:
            carry = _take(out, -1)
        pieces.append(out)
    solutions = jax.tree.map(lambda *xs: jnp.concatenate(xs), *pieces)
    return _take(solutions, slice(0, m))


# --------------------------------------------------------------------------------------
# The least-squares problem


class _Problem(eqx.Module):
    """The measurements that enter the fit, the parameter map and everything fixed."""

    pmap: ParameterMap
    robot: Robot  # the initial robot (leaves the map scales)
    tip_mass: Array | None
    rotations: Float[Array, "points tubes"]
    translations: Float[Array, "points tubes"]
    measured: Float[Array, "points 3"]
    measured_rotations: Float[Array, "points 3 3"] | None
    sqrt_weights: Float[Array, " points"]
    orientation_weight: Array
    # the first registration estimate: y = y_bar + exp(phi) R0 (q - p_bar) + delta
    rotation0: Float[Array, "3 3"]
    source_centroid: Float[Array, " 3"]
    target_centroid: Float[Array, " 3"]
    options: dict
    # The solver's variable x maps to z = origin + step * x (see `_fit`).
    origin: Float[Array, " parameters"]
    step: Float[Array, " parameters"]

    def model(self, z) -> Model:
        return build_model(self.pmap, z, self.robot, self.tip_mass)

    def registration(self, model: Model) -> Registration:
        R = rotation_from_vector(model.registration_rotation) @ self.rotation0
        t = self.target_centroid + model.registration_translation - R @ self.source_centroid
        return Registration(R, t)

    def observe(self, model: Model, solutions: Solution):
        """Predicted tracked points `(m, 3)` and tip frames `(m, 3, 3)`, tracker frame."""
        return self.observe_pose(model, solutions.tip_position, solutions.tip_rotation)

    def observe_pose(self, model: Model, tips, frames):
        """As `observe`, from the tip positions `(m, 3)` and frames `(m, 3, 3)`."""
        reg = self.registration(model)
        return reg(tips + frames @ model.tip_offset), reg.rotation @ frames

    def rows(self, model: Model, tips, frames):
        """The weighted residuals in mm (orientation rows: mm through
        `orientation_weight`) of the tip poses `tips`, `frames` under `model`."""
        predicted, frames = self.observe_pose(model, tips, frames)
        rows = [self.measured - predicted]
        if self.measured_rotations is not None:
            error = rotation_vector(jnp.swapaxes(frames, -1, -2) @ self.measured_rotations)
            rows.append(self.orientation_weight * error)
        r = jnp.concatenate(rows, axis=1) * self.sqrt_weights[:, None]
        return r.reshape(-1) / _UNIT

    def residuals(self, z, warm: Solution):
        """Weighted residuals (see `rows`) and the equilibria, each measurement
        warm-started from its equilibrium in `warm`."""
        model = self.model(z)
        kwargs = _solve_keywords(self.options, model)

        def one(a, b, guess):
            return _solve_one(model, a, b, guess, kwargs, branch="nearest")

        solutions = jax.vmap(one)(self.rotations, self.translations, warm)
        return self.rows(model, solutions.tip_position, solutions.tip_rotation), solutions

    def jacobian(self, z, solutions: Solution):
        r"""The Jacobian of `residuals` with respect to `z`, at its equilibria `solutions`.

        Each tip pose's derivatives come from the implicit function theorem at its root, in
        one integration pushed forward in the directions of $(z, x)$ (as [`tip_jacobian`][]
        does for the actuation), not from forward mode through `solve`, whose branch search,
        closing pass and stability margin would carry the tangents too (a program about
        twice the size, and a second solve per measurement). The rest of the map (offsets,
        tracked point, registration) is differentiated by forward mode, with the poses'
        derivatives put in as tangents."""
        integrator = self.options.get("integrator", FixedSteps())
        dtype = z.dtype

        def inputs(z, a, b):
            model = self.model(z)
            loads = make_loads("calibrate", model.robot, *self.load_keywords(model), dtype)
            return model.robot, a + model.rotation_offset, b + model.translation_offset, loads

        def derivatives(a, b, solution):
            robot, _, _, loads = inputs(z, a, b)
            x = unknowns_from_guess(robot, solution, loads is not None, dtype)
            return implicit_pose_derivatives(integrator, lambda z: inputs(z, a, b), z, x)

        dp, dR = jax.vmap(derivatives)(self.rotations, self.translations, solutions)
        tips, frames = solutions.tip_position, solutions.tip_rotation

        def linearised(w):
            # The poses' values at z, with tangents dp (w - z), dR (w - z).
            d = w - z
            return self.rows(self.model(w), tips + dp @ d, frames + dR @ d)

        return jax.jacfwd(linearised)(z)

    def load_keywords(self, model: Model):
        """`(tip_force, tip_moment, gravity)` of every solve under `model` (None if not
        given)."""
        kwargs = _solve_keywords(self.options, model)
        return tuple(kwargs.get(key) for key in _LOAD_KEYWORDS)


@jax.custom_jvp
def _with_jacobian(x, r, J):
    """`r`, with the tangent `J dx`: the Jacobian, computed beforehand, as a matrix."""
    return r


@_with_jacobian.defjvp
def _with_jacobian_jvp(primals, tangents):
    _, r, J = primals
    return r, J @ tangents[0]


def _evaluate(problem: _Problem, z, warm, best):
    """Residuals (mm), their Jacobian with respect to `z` and the equilibria.

    The equilibria first, then, only if every measurement found one and the cost is no
    worse than `best` (else the trial is rejected anyway), the Jacobian at them
    (`_Problem.jacobian`: one integration per measurement, no further solve). The first
    pass keeps a measurement without equilibrium away from the derivatives, whose linear
    solves would stop the whole batch on its NaNs.
    """
    r0, solutions0 = problem.residuals(z, warm)
    finite = jnp.all(jnp.isfinite(r0))
    worth = finite & (0.5 * jnp.sum(r0**2) <= best)

    def with_jacobian():
        J = problem.jacobian(z, solutions0)
        ok = jnp.all(jnp.isfinite(J))
        return jnp.where(ok, r0, jnp.nan), jnp.where(ok, J, 0.0), solutions0

    def without():
        # NaN makes the trial's cost NaN: optimistix rejects it. A finite but worse cost
        # is rejected by the trust region test on its own.
        r = jnp.where(finite, r0, jnp.nan)
        return r, jnp.zeros((r0.shape[0], z.shape[0]), r0.dtype), solutions0

    return jax.lax.cond(worth, with_jacobian, without)


def _least_squares_function(x, args):
    problem, warm, best, shapes_only = args
    if shapes_only:
        # What optimistix's `init` traces for the shapes of the outputs and the structure
        # of the linearisation (always `J dx`): skip tracing the solver there.
        rows = 3 if problem.measured_rotations is None else 6
        r = jnp.zeros((problem.rotations.shape[0] * rows,), x.dtype)
        J = jnp.zeros((r.shape[0], x.shape[0]), x.dtype)
        return _with_jacobian(x, r, J), (warm, r, J)
    z = problem.origin + problem.step * jax.lax.stop_gradient(x)
    r, J, solutions = _evaluate(problem, z, warm, best)
    J = J * problem.step[None, :]
    return _with_jacobian(x, r, J), (solutions, r, J)


def _print_iteration(verbose, k, rms_mm, accepted):
    if not verbose:
        return
    print(
        f"calibrate: iteration {int(k):3d}  RMS {float(rms_mm):.5f} mm"
        + ("" if bool(accepted) else "  (step rejected; more damping)")
    )


#: Consecutive rejected steps after which the cost is taken as minimal (the trust region
#: has shrunk by 0.25^10 ~ 1e-6 without finding a decrease).
_MAX_REJECTIONS = 10


@jit
def _fit(problem: _Problem, warm, solver, max_iterations, verbose):
    """Levenberg--Marquardt in `x` (z = origin + step x, from x = 0), each evaluation
    warm-started from the equilibria of the last accepted iterate. One `lax.while_loop`
    over optimistix's own steps."""
    import optimistix as optx  # (not with the package: see `_integrator._diffrax`)

    fn = _least_squares_function
    x0 = jnp.zeros_like(problem.origin)
    best0 = jnp.asarray(jnp.inf, x0.dtype)
    shapes = (problem, warm, best0, True)
    f_struct, aux_struct = eqx.filter_eval_shape(fn, x0, shapes)
    tags = frozenset()
    options: dict[str, Any] = {}
    state = solver.init(fn, x0, shapes, options, f_struct, aux_struct, tags)
    # The solver's state holds the Jacobian operator, whose static part (a jaxpr) cannot be
    # carried by a while loop: carry the arrays and re-attach the rest (as optimistix does).
    dynamic, static = eqx.partition(state, eqx.is_array)
    points = problem.rotations.shape[0]

    def stop(x, state, args):
        terminate, result = solver.terminate(fn, x, args, options, state, tags)
        return terminate, optx.RESULTS.where(
            jnp.all(jnp.isfinite(x)), result, optx.RESULTS.nonfinite
        )

    def cond(carry):
        x, dynamic, warm, best, k, rejections, flat = carry
        terminate, result = stop(x, eqx.combine(dynamic, static), (problem, warm, best, False))
        running = ~terminate & ~flat & (result == optx.RESULTS.successful)
        return running & (k < max_iterations) & (rejections < _MAX_REJECTIONS)

    def body(carry):
        x, dynamic, warm, best, k, rejections, _ = carry
        state = eqx.combine(dynamic, static)
        x_new, state, _ = solver.step(fn, x, (problem, warm, best, False), options, state, tags)
        # `state.aux` is what the last accepted evaluation returned: its equilibria are the
        # warm starts of the next trial (so that every measurement stays on its branch),
        # its residuals and Jacobian are those at the iterate.
        solutions, r, _ = state.aux
        accepted = (k == 0) | jnp.any(x_new != x)
        # `verbose` is traced, so that a quiet and a verbose fit share one compilation.
        rms = jnp.sqrt(jnp.sum(r**2) / points)
        jax.debug.callback(_print_iteration, verbose, k + 1, rms, accepted, ordered=True)
        rejections = jnp.where(accepted, 0, rejections + 1)
        dynamic = eqx.partition(state, eqx.is_array)[0]
        cost = 0.5 * jnp.sum(r**2)
        # Besides optimistix's test (small steps in x and in r), stop when an accepted step
        # lowers the cost by less than `rtol` relative: with noisy data the residual stays
        # finite and the last digits of the cost are all that is left to gain.
        flat = accepted & (k > 0) & (best - cost <= solver.rtol * best)
        return x_new, dynamic, solutions, cost, k + 1, rejections, flat

    zero = jnp.zeros((), int)
    init = (x0, dynamic, warm, best0, zero, zero, jnp.zeros((), bool))
    x, dynamic, warm, best, k, rejections, flat = jax.lax.while_loop(cond, body, init)
    state = eqx.combine(dynamic, static)
    terminated, result = stop(x, state, (problem, warm, best, False))
    terminated = terminated | flat
    solutions, r, J = state.aux
    z = problem.origin + problem.step * x
    # J is with respect to x; the statistics want it with respect to z.
    J = J / problem.step[None, :]
    return z, solutions, r, J, k, terminated | (rejections >= _MAX_REJECTIONS), result


def _observe(problem: _Problem, z, solutions):
    return _observe_jit(*_canonical((problem, z, solutions)))


@jit
def _observe_jit(problem: _Problem, z, solutions):
    model = problem.model(z)
    predicted, frames = problem.observe(model, solutions)
    return predicted, frames, problem.registration(model), model


# --------------------------------------------------------------------------------------
# What a calibration returns


class Calibration(eqx.Module):
    r"""The result of [`calibrate`][].

    **Attributes:**

    - `robot`: the fitted [`Robot`][] (e.g. `robot.tubes[i].precurvature.curvature`).
    - `registration`: the fitted (or given) [`Registration`][], robot base frame to tracker
      frame.
    - `rotation_offset`, `translation_offset`: `(n,)` actuator zeros, rad and m (added to
      the commanded actuations; zero unless fitted).
    - `tip_offset`: `(3,)` the tracked point in the tip frame, m (zero unless fitted).
    - `names`, `units`: one per fitted parameter (see `_parameters` for the naming).
    - `values`, `initial_values`, `standard_errors`: `(p,)` physical values, SI. NaN in
      `values` and `standard_errors` where a parameter is not identifiable.
    - `identifiable`: `(p,)` bool.
    - `covariance`, `correlation`: `(p, p)`, $\hat\sigma^2 (J^\top J)^{-1}$ mapped to the
      physical values (NaN rows and columns where not identifiable).
    - `singular_values`: of $J$ (mm per unit of the scaled parameters), largest first.
    - `sigma`: $\hat\sigma$, the residual scale, m.
    - `measured`, `predicted`: `(m, 3)` the measured and the fitted model's tracked points,
      tracker frame, m. `residuals`: `(m, 3)` their difference, measured minus predicted
      (unweighted). `errors`: `(m,)` their norms. `orientation_errors`: `(m,)` angle
      between measured and predicted tip frames, rad (when orientations were given).
    - `rms_error`, `max_error`: $\sqrt{\tfrac1m \sum_j \|e_j\|^2}$ and $\max_j \|e_j\|$
      over the measurements used, m. `initial_residuals`, `initial_rms_error`: the same
      for the initial parameters.
    - `used`: `(m,)` which measurements entered the fit (weight > 0).
    - `solutions`: the [`Solution`][]s at the measurements (leading axis `m`).
    - `converged`: whether Levenberg--Marquardt met its tolerance; `message`.
    - `num_iterations`: Levenberg--Marquardt steps (each one evaluation with Jacobian);
      `num_branch_updates`: how often the branches were re-assigned (see `path`).
    - `time_s`: wall time of the calibration, compilation included, s.
    - `path`: whether the measurements were solved as a path.

    `predict(rotations, translations)` gives the fitted model's tips for new actuations;
    `summary()` a table of the parameters; `parameters` a dict name -> (value, standard
    error).
    """

    robot: Robot
    registration: Registration
    rotation_offset: Float[Array, " tubes"]
    translation_offset: Float[Array, " tubes"]
    tip_offset: Float[Array, " 3"]
    values: np.ndarray
    initial_values: np.ndarray
    standard_errors: np.ndarray
    identifiable: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    singular_values: np.ndarray
    sigma: float
    measured: np.ndarray
    predicted: np.ndarray
    residuals: np.ndarray
    errors: np.ndarray
    orientation_errors: np.ndarray | None
    rms_error: float
    max_error: float
    initial_residuals: np.ndarray
    initial_rms_error: float
    used: np.ndarray
    solutions: Solution
    tip_mass: Array | None
    names: tuple[str, ...] = eqx.field(static=True)
    units: tuple[str, ...] = eqx.field(static=True)
    converged: bool = eqx.field(static=True)
    message: str = eqx.field(static=True)
    num_iterations: int = eqx.field(static=True)
    num_branch_updates: int = eqx.field(static=True)
    time_s: float = eqx.field(static=True)
    path: bool = eqx.field(static=True)
    # The solve keywords of the fit (loads are arrays: leaves, not static).
    options: dict

    @property
    def parameters(self) -> dict[str, tuple[float, float]]:
        """`{name: (value, standard error)}`, SI (NaN where not identifiable)."""
        return {
            n: (float(v), float(s))
            for n, v, s in zip(self.names, self.values, self.standard_errors)
        }

    def _model(self) -> Model:
        return Model(
            robot=self.robot,
            rotation_offset=self.rotation_offset,
            translation_offset=self.translation_offset,
            tip_offset=self.tip_offset,
            registration_rotation=jnp.zeros(3),
            registration_translation=jnp.zeros(3),
            tip_mass=self.tip_mass,
        )

    def predict(
        self,
        rotations: Float[ArrayLike, "points tubes"],
        translations: Float[ArrayLike, "points tubes"] | None = None,
        *,
        return_solutions: bool = False,
    ):
        r"""Predicted tracked points `(k, 3)`, tracker frame, m, at new actuations.

        **Arguments:**

        - `rotations`, `translations`: `(k, n)` commanded actuations (the actuator offsets
          are added), rad and m; `translations` may be `(n,)` (held) or None (zero).
        - `return_solutions`: also return the [`Solution`][]s (robot frame).

        With `path=True` the actuations are solved in order, continuing from the last
        measurement of the fit (as the robot would move on from there); otherwise each on
        its own. Points without an equilibrium are NaN.
        """
        n = self.robot.num_tubes
        rotations, translations = _actuations("predict", n, rotations, translations)
        carry = _take(self.solutions, -1) if self.path else None
        solutions = solve_measurements(
            self._model(), rotations, translations, self.options, self.path, carry
        )
        tips = solutions.tip_position + solutions.tip_rotation @ self.tip_offset
        predicted = np.asarray(self.registration(tips))
        return (predicted, solutions) if return_solutions else predicted

    def summary(self, *, digits: int = 4) -> str:
        """A text table: each parameter's initial and fitted value and standard error."""
        width = max(9, *(len(n) for n in self.names))
        lines = [
            f"{'parameter':<{width}}  {'unit':<6}  {'initial':>12}  {'fitted':>12}  "
            f"{'std. error':>10}"
        ]
        for name, unit, v0, v, se, ok in zip(
            self.names,
            self.units,
            self.initial_values,
            self.values,
            self.standard_errors,
            self.identifiable,
        ):
            fitted = f"{v:>12.{digits}g}" if ok else f"{'n/a':>12}"
            error = f"{se:>10.2g}" if ok else "not identifiable"
            initial = f"{v0:>12.{digits}g}"
            lines.append(f"{name:<{width}}  {unit or '-':<6}  {initial}  {fitted}  {error}")
        lines.append(
            f"RMS error {1e3 * self.rms_error:.4f} mm (initial {1e3 * self.initial_rms_error:.4f}"
            f" mm), max {1e3 * self.max_error:.4f} mm over {int(np.sum(self.used))} points; "
            f"{self.num_iterations} iterations, {self.time_s:.1f} s"
        )
        return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Statistics


def _statistics(pmap: ParameterMap, z, r_mm, J, count: int, rcond: float, floor: float):
    """Covariance, standard errors and identifiability (see the module docstring)."""
    p = pmap.size
    r = np.asarray(r_mm, dtype=float)
    J = np.asarray(J, dtype=float)
    dof = count - p
    sigma2 = float(r @ r) / dof if dof > 0 else np.nan  # mm^2
    _, S, Vt = np.linalg.svd(J, full_matrices=False)
    threshold = max(rcond * (S[0] if S.size else 0.0), floor * np.sqrt(max(count, 1)))
    null = S <= threshold
    involvement = np.sum(Vt[null] ** 2, axis=0)
    identifiable = involvement <= 1e-4
    kept = ~null
    Cz = (Vt[kept].T / S[kept] ** 2) @ Vt[kept] * sigma2
    D = np.asarray(pmap.derivatives(jnp.asarray(z)), dtype=float)
    C = D[:, None] * Cz * D[None, :]
    C[~identifiable, :] = np.nan
    C[:, ~identifiable] = np.nan
    se = np.sqrt(np.abs(np.diag(C)))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = C / np.outer(se, se)
    return dict(
        covariance=C,
        standard_errors=se,
        correlation=correlation,
        identifiable=identifiable,
        singular_values=S,
        null_directions=Vt[null],
        sigma=np.sqrt(sigma2) * _UNIT if np.isfinite(sigma2) else np.nan,
        dof=dof,
    )


_HINTS = {
    "youngs_modulus": (
        "Only ratios of the tubes' stiffnesses are observable from tip positions without a "
        "known load: leave one tube's Young's modulus out of `fit` (or measure under a known "
        "tip_force or gravity)."
    ),
    "shear_modulus": (
        "Only ratios of stiffnesses are observable without a known load: leave one modulus "
        "out of `fit`."
    ),
    "rotation_offset": (
        "A common rotation offset of all tubes turns the whole robot about its axis, which "
        "the registration already does: leave one tube's rotation offset out of `fit`."
    ),
}


def _warn_identifiability(names, stats) -> None:
    if np.all(stats["identifiable"]):
        return
    parts = []
    for v in stats["null_directions"]:
        order = np.argsort(-np.abs(v))
        terms = [f"{v[k]:+.2f} {names[k]}" for k in order if abs(v[k]) > 1e-2][:6]
        parts.append(" ".join(terms))
    quantities = {names[k].split(":")[0] for k in np.flatnonzero(~stats["identifiable"])}
    hints = [_HINTS[q] for q in sorted(quantities) if q in _HINTS]
    bad = [names[k] for k in np.flatnonzero(~stats["identifiable"])]
    warnings.warn(
        "calibrate: not identifiable from these measurements: "
        + ", ".join(bad)
        + ". The data do not determine "
        + ("this combination" if len(parts) == 1 else "these combinations")
        + " of the (scaled) parameters: "
        + "; ".join(parts)
        + ". They are reported as NaN and left at their initial values in the robot. "
        + " ".join(hints),
        IdentifiabilityWarning,
        stacklevel=3,
    )


# --------------------------------------------------------------------------------------
# The public function


def _expand(mask, x):
    return mask.reshape(mask.shape + (1,) * (x.ndim - 1))


def _candidates(model, rotations, translations, options, path) -> list[Solution]:
    """Equilibria the robot may be on at each measurement: along the path, and along it
    from its end (which differs past a snap: the other side of the hysteresis); or, with
    `path=False`, from the solver's own starts."""
    forward = solve_measurements(model, rotations, translations, options, path)
    if not path:
        return [forward]
    backward = solve_measurements(model, rotations[::-1], translations[::-1], options, path)
    return [forward, _take(backward, slice(None, None, -1))]


def _nearest(problem, z, candidates, measured, current=None):
    """Per measurement, the candidate whose predicted point lies nearest the measurement,
    and which one it is (an index into `[current] + candidates`; ties go to the first)."""
    options = ([] if current is None else [current]) + list(candidates)
    distances = []
    for candidate in options:
        predicted = np.asarray(_observe(problem, z, candidate)[0])
        d = np.linalg.norm(predicted - measured, axis=1)
        distances.append(np.where(np.isfinite(d), d, np.inf))
    choice = np.argmin(np.stack(distances), axis=0)
    index = jnp.asarray(choice)
    picked = jax.tree.map(lambda *xs: jnp.stack(xs)[index, jnp.arange(index.shape[0])], *options)
    return picked, choice


def _first_registration(solutions, measured, w, ok, fixed: Registration | None) -> dict:
    """The registration the fit starts from (see the module docstring), as the fields of
    `_Problem`: Kabsch on the measurements with an equilibrium, or the given one."""
    dtype = jnp.result_type(float)
    if fixed is None:
        tips = np.asarray(solutions.tip_position)
        R0, _, p_bar, y_bar = kabsch(tips[ok], measured[ok], w[ok])
    else:
        R0 = np.asarray(fixed.rotation)
        p_bar, y_bar = np.zeros(3), np.asarray(fixed.translation)
    return dict(
        rotation0=jnp.asarray(R0, dtype),
        source_centroid=jnp.asarray(p_bar, dtype),
        target_centroid=jnp.asarray(y_bar, dtype),
    )


def _actuations(caller: str, n: int, rotations, translations):
    rotations = np.asarray(rotations, dtype=float)
    if rotations.ndim != 2 or rotations.shape[1] != n or rotations.shape[0] < 1:
        raise ValueError(
            f"{caller}: `rotations` must have shape (m, {n}): one row per measurement, one "
            f"column per tube (innermost first), rad; got {rotations.shape}."
        )
    m = rotations.shape[0]
    if translations is None:
        translations = np.zeros(n)
    translations = np.asarray(translations, dtype=float)
    if translations.shape == (n,):
        translations = np.broadcast_to(translations, (m, n))
    if translations.shape != (m, n):
        raise ValueError(
            f"{caller}: `translations` must have shape ({m}, {n}) or ({n},), m; got "
            f"{translations.shape}."
        )
    for name, value in (("rotations", rotations), ("translations", translations)):
        bad = np.flatnonzero(~np.all(np.isfinite(value), axis=1))
        if bad.size:
            raise ValueError(f"{caller}: `{name}` is not finite in row(s) {bad[:10].tolist()}.")
    return rotations, np.array(translations)


def _split_options(caller: str, solve_options: dict) -> dict:
    for key in _CONTROLLED:
        if key in solve_options:
            raise ValueError(
                f"{caller}: `{key}` is chosen by {caller} itself (warm starts along the "
                "path, branch='stable' on the path and 'nearest' while fitting, throw=False); "
                "leave it out."
            )
    dtype = jnp.result_type(float)
    options = {}
    for key, value in solve_options.items():
        if key in _LOAD_KEYWORDS:
            value = jnp.asarray(value, dtype)
            if value.shape != (3,):
                raise ValueError(
                    f"{caller}: `{key}` must have shape (3,), world frame; got {value.shape}."
                )
        options[key] = value
    return options


def _setup(
    robot,
    rotations,
    translations,
    measured_tip_positions,
    *,
    fit,
    registration,
    measured_tip_rotations,
    orientation_weight,
    weights,
    path,
    initial_parameters,
    parameter_names,
    tip_mass,
    max_iterations,
    tolerance,
    say,
    started,
    solve_options,
) -> SimpleNamespace:
    """Everything `calibrate` checks and prepares before the fit: the parameter map, the
    equilibria at the initial parameters (their branches chosen) and the `_Problem`."""
    dtype = jnp.result_type(float)
    options = _split_options("calibrate", solve_options)
    functions = [f for f in ([fit] if callable(fit) else list(fit)) if callable(f)]
    if functions and robot is None:
        if initial_parameters is None:
            raise ValueError(
                "calibrate: a function in `fit` needs `initial_parameters` (the vector to "
                "start from)."
            )
        robot = functions[0](jnp.asarray(initial_parameters, dtype))
    if not isinstance(robot, Robot):
        raise TypeError(
            "calibrate: `robot` must be a cj.Robot (the initial guess); got "
            f"{type(robot).__name__}."
        )
    n = robot.num_tubes
    rotations, translations = _actuations("calibrate", n, rotations, translations)
    m = rotations.shape[0]
    measured = np.asarray(measured_tip_positions, dtype=float)
    if measured.shape != (m, 3):
        raise ValueError(
            f"calibrate: `measured_tip_positions` must have shape ({m}, 3), one row per "
            f"measurement, m; got {measured.shape}."
        )
    if not np.all(np.isfinite(measured)):
        bad = np.flatnonzero(~np.all(np.isfinite(measured), axis=1))
        raise ValueError(
            f"calibrate: `measured_tip_positions` is not finite in row(s) {bad[:10].tolist()}; "
            "drop those rows (or give them any finite value and weight 0)."
        )
    measured_R = None
    if measured_tip_rotations is not None:
        measured_R = np.asarray(measured_tip_rotations, dtype=float)
        if measured_R.shape != (m, 3, 3):
            raise ValueError(
                f"calibrate: `measured_tip_rotations` must have shape ({m}, 3, 3); got "
                f"{measured_R.shape}."
            )
        error = np.abs(measured_R @ np.swapaxes(measured_R, -1, -2) - np.eye(3)).max()
        if not error < 1e-6:
            raise ValueError(
                "calibrate: `measured_tip_rotations` must be rotation matrices (orthonormal; "
                f"|R R^T - I| is {error:.2g})."
            )
        if not orientation_weight > 0:
            raise ValueError(
                f"calibrate: `orientation_weight` must be positive (m/rad); got "
                f"{orientation_weight}."
            )
    w = np.ones(m) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (m,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise ValueError(
            f"calibrate: `weights` must be ({m},) finite, >= 0 and not all zero; got "
            f"shape {w.shape}."
        )
    if int(max_iterations) < 0 or not tolerance > 0:
        raise ValueError("calibrate: `max_iterations` must be >= 0 and `tolerance` > 0.")
    if isinstance(registration, Registration):
        fixed_registration, fit_registration = registration, False
    elif isinstance(registration, bool):
        fixed_registration, fit_registration = (
            (None if registration else Registration()),
            bool(registration),
        )
    else:
        raise TypeError(
            "calibrate: `registration` must be True (fit it), False (the tracker measures in "
            f"the robot's base frame) or a cj.Registration; got {type(registration).__name__}."
        )
    pmap = parse_fit(
        fit,
        robot,
        registration=fit_registration,
        initial_parameters=initial_parameters,
        parameter_names=parameter_names,
        tip_mass=tip_mass,
        has_gravity="gravity" in options,
    )
    if tip_mass is not None and "gravity" not in options:
        raise ValueError("calibrate: `tip_mass` needs `gravity=` (m/s^2, world frame).")
    integrator = options.get("integrator", FixedSteps())
    if isinstance(integrator, FixedSteps) and integrator.steps is None:
        # The step rule gives a traced robot the same steps as a concrete one, but through
        # a loop of dynamic length; the fit pins the initial robot's steps instead (static
        # loops, one discretisation for every solve of the fit).
        substeps = static_substeps(integrator, robot)
        options["integrator"] = FixedSteps(
            solver=integrator.solver, steps=substeps * integrator.points_per_section
        )

    z0 = pmap.initial
    tip_mass0 = None if tip_mass is None else jnp.asarray(tip_mass, dtype)
    model0 = build_model(pmap, z0, robot, tip_mass0)
    candidates = _candidates(model0, rotations, translations, options, path)
    say(f"calibrate: {m} measurements solved ({time.perf_counter() - started:.1f} s)")
    used = w > 0
    rows = np.flatnonzero(used)
    ok = used & np.asarray(candidates[0].converged)
    if not np.any(ok):
        raise ValueError(
            "calibrate: no measurement has an equilibrium at the initial parameters; check "
            "the robot and the actuations (translations must satisfy the constraints of "
            "cj.solve)."
        )
    registration0 = _first_registration(candidates[0], measured, w, ok, fixed_registration)
    # Only the measurements that enter the cost enter the problem (one without an
    # equilibrium would otherwise poison the derivatives of the whole batch); the others
    # still take part in the path.
    problem = _Problem(
        pmap=pmap,
        robot=robot,
        tip_mass=tip_mass0,
        rotations=jnp.asarray(rotations[rows], dtype),
        translations=jnp.asarray(translations[rows], dtype),
        measured=jnp.asarray(measured[rows], dtype),
        measured_rotations=None if measured_R is None else jnp.asarray(measured_R[rows], dtype),
        sqrt_weights=jnp.asarray(np.sqrt(w[rows]), dtype),
        orientation_weight=jnp.asarray(orientation_weight, dtype),
        options=options,
        origin=z0,
        step=jnp.ones_like(z0),
        **registration0,
    )
    held, choice = _nearest(problem, z0, candidates, measured)
    other = used & ~(
        np.linalg.norm(
            np.asarray(held.tip_position) - np.asarray(candidates[0].tip_position), axis=1
        )
        <= 1e-6
    )
    if np.any(other):
        say(
            f"calibrate: {int(np.sum(other))} measurement(s) are nearer the branch followed "
            "from the end of the path; starting them there"
        )
        ok = used & np.asarray(held.converged)
        problem = eqx.tree_at(
            lambda p: (p.rotation0, p.source_centroid, p.target_centroid),
            problem,
            tuple(_first_registration(held, measured, w, ok, fixed_registration).values()),
        )
    failed = np.flatnonzero(~np.asarray(held.converged) & used)
    if failed.size:
        first = _take(held, int(failed[0]))
        raise ValueError(
            f"calibrate: no equilibrium at the initial parameters for measurement(s) "
            f"{failed[:10].tolist()}{' ...' if failed.size > 10 else ''} (row "
            f"{int(failed[0])}: {first.message}) Give them weight 0, or check the "
            "actuations (translations must satisfy the constraints of cj.solve)."
        )
    return SimpleNamespace(
        robot=robot,
        pmap=pmap,
        problem=problem,
        held=held,
        used=used,
        rows=rows,
        rotations=rotations,
        translations=translations,
        measured=measured,
        measured_R=measured_R,
        options=options,
        z0=z0,
        m=m,
    )


def calibrate(
    robot: Robot | None,
    rotations: Float[ArrayLike, "points tubes"],
    translations: Float[ArrayLike, "points tubes"] | None,
    measured_tip_positions: Float[ArrayLike, "points 3"],
    *,
    fit: Sequence[str | Callable] | str | Callable = ("curvature",),
    registration: bool | Registration = True,
    measured_tip_rotations: Float[ArrayLike, "points 3 3"] | None = None,
    orientation_weight: float = 0.01,
    weights: Float[ArrayLike, " points"] | None = None,
    path: bool = True,
    initial_parameters: ArrayLike | None = None,
    parameter_names: Sequence[str] | None = None,
    tip_mass: float | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-6,
    max_branch_updates: int = 3,
    rcond: float = 1e-7,
    identifiability_floor: float = 1e-7,
    verbose: bool = False,
    **solve_options,
) -> Calibration:
    r"""Fit a robot's parameters to measured tip positions (and orientations).

    **Arguments:**

    - `robot`: the initial [`Robot`][] (the fit starts from its values; its structure is
      kept). With a function in `fit`, pass `None` (the robot is that function's at
      `initial_parameters`).
    - `rotations`: `(m, n)` commanded base rotations, rad, one row per measurement.
    - `translations`: `(m, n)` commanded translations, m (or `(n,)` held, or None: zero).
    - `measured_tip_positions`: `(m, 3)` the tracked point at each, tracker frame, m.
    - `fit`: what is free, a sequence of names: `"curvature"`, `"straight_length"` (where
      the curved part starts), `"youngs_modulus"`, `"poisson_ratio"` or `"shear_modulus"`
      (whichever each tube was given: its torsional stiffness), `"rotation_offset"` and
      `"translation_offset"` (actuator zeros), `"tip_offset"` (the tracked point relative to
      the tip frame, 3 values), and with `gravity` among the solve options `"density"` and
      `"tip_mass"`. `"name"` fits every tube where it applies, `"name:K"` tube K (1 =
      innermost), `"name:shared"` one value for all tubes. Or a function from a parameter
      vector to a `Robot` (with `initial_parameters`, and optionally `parameter_names`),
      alone or with the actuator and tracker names. Note that without a known load only
      *ratios* of the moduli are observable from positions: fitting every tube's Young's
      modulus leaves their common scale undetermined (reported as not identifiable).
    - `registration`: `True` (default) fits the rigid transform from the robot's base frame
      to the tracker's frame (6 parameters) with the model; `False`: the tracker measures in
      the robot's base frame; a [`Registration`][]: a known transform, held fixed.
    - `measured_tip_rotations`: optional `(m, 3, 3)` measured tip frames (columns: the
      body axes, tracker frame); their residual is the rotation angle times
      `orientation_weight` (m/rad).
    - `weights`: optional `(m,)` weights $w_j \ge 0$ of the measurements in the cost (0
      leaves one out, e.g. a point without a valid equilibrium or an outlier).
    - `path`: the measurements were taken along a commanded path, in this order: solve them
      warm-started one from the next (the branch the robot followed, snaps included).
      `False`: each is solved on its own from the default start.
    - `tip_mass`: a point mass at the tip, kg (its weight is added to `tip_force`; needs
      `gravity`); the initial value when `"tip_mass"` is fitted.
    - `max_iterations`, `tolerance`: of Levenberg--Marquardt (relative and absolute, on the
      scaled parameters and on the residuals in mm).
    - `max_branch_updates`: how often the path may be re-solved with the fitted parameters
      and the fit continued when measurements changed branch.
    - `rcond`, `identifiability_floor`: a direction of the scaled parameters is not
      identifiable when its singular value of the Jacobian is below `rcond` times the
      largest, or when a unit change along it moves the predictions by less than
      `identifiability_floor` metres RMS.
    - `verbose`: print a line per iteration.
    - `**solve_options`: passed to every [`solve`][] (`integrator`, `rtol`, `atol`,
      `max_steps`, and the loads `tip_force`, `tip_moment`, `gravity` where `solve`
      takes them). The default integrator is `cj.FixedSteps()` resolved for the initial
      robot once, so that every solve of the fit uses the same discretisation.

    **Returns:** a [`Calibration`][].

    **Raises:** `ValueError` for malformed inputs (naming the argument) and when a
    measurement that enters the fit has no equilibrium at the initial parameters (give it
    weight 0, or fix the actuation).
    """
    started = time.perf_counter()
    say = print if verbose else (lambda *_: None)
    setup = _setup(
        robot,
        rotations,
        translations,
        measured_tip_positions,
        fit=fit,
        registration=registration,
        measured_tip_rotations=measured_tip_rotations,
        orientation_weight=orientation_weight,
        weights=weights,
        path=path,
        initial_parameters=initial_parameters,
        parameter_names=parameter_names,
        tip_mass=tip_mass,
        max_iterations=max_iterations,
        tolerance=tolerance,
        say=say,
        started=started,
        solve_options=solve_options,
    )
    pmap, problem, held, used, rows = (
        setup.pmap,
        setup.problem,
        setup.held,
        setup.used,
        setup.rows,
    )
    rotations, translations, measured, measured_R = (
        setup.rotations,
        setup.translations,
        setup.measured,
        setup.measured_R,
    )
    options, z0, dtype = setup.options, setup.z0, jnp.result_type(float)
    initial_predicted, _, _, _ = _observe(problem, z0, held)
    import optimistix as optx  # (not with the package: see `_integrator._diffrax`)

    solver = optx.LevenbergMarquardt(rtol=float(tolerance), atol=float(tolerance))
    # Scale the solver's variables so that every column of the Jacobian at the start has
    # the same norm: optimistix damps with lambda I, so this makes the damping act like
    # Marquardt's diag(J^T J) (and a first lambda = 1 like Nielsen's 1e-2 max diag). One
    # evaluation of the same compiled fit; directions the data do not see keep unit scale.
    _, _, _, J0, _, _, _ = _fit(
        _canonical(problem), _canonical(_take(held, rows)), solver, np.asarray(1), np.asarray(False)
    )
    norms = np.linalg.norm(np.asarray(J0), axis=0)
    ok = norms > 1e-8 * max(norms.max(), 1e-300)
    step = np.where(ok, 10.0 / np.where(ok, norms, 1.0), 1.0)
    problem = eqx.tree_at(lambda p: p.step, problem, jnp.asarray(step, dtype))
    say(f"calibrate: Jacobian at the start ({time.perf_counter() - started:.1f} s)")

    z = z0
    iterations = 1
    updates = 0
    while True:
        problem = eqx.tree_at(lambda p: p.origin, problem, z)
        z, solutions, r, J, k, terminated, result = _fit(
            _canonical(problem),
            _canonical(_take(held, rows)),
            solver,
            np.asarray(int(max_iterations)),
            np.asarray(bool(verbose)),
        )
        iterations += int(k)
        held = jax.tree.map(lambda a, f: a.at[rows].set(f), held, solutions)
        # The branches again, with the fitted parameters: where another equilibrium the
        # robot could be on (along the path from either end) is nearer the measurement,
        # the fit continues from there.
        candidates = _candidates(problem.model(z), rotations, translations, options, path)
        new, choice = _nearest(problem, z, candidates, measured, current=held)
        moved = np.linalg.norm(np.asarray(new.tip_position) - np.asarray(held.tip_position), axis=1)
        changed = used & (choice > 0) & ~(moved <= 1e-6)
        if not np.any(changed) or max_branch_updates <= updates:
            break
        updates += 1
        say(
            f"calibrate: {int(changed.sum())} measurement(s) are nearer another branch with "
            "the fitted parameters; continuing the fit from there"
        )
        held = new
    # Measurements outside the cost: the equilibrium along the path.
    held = jax.tree.map(
        lambda h, c: jnp.where(_expand(jnp.asarray(used), h), h, c), held, candidates[0]
    )
    off_path = used & ~(
        np.linalg.norm(
            np.asarray(candidates[0].tip_position) - np.asarray(held.tip_position), axis=1
        )
        <= 1e-6
    )
    if path and np.any(off_path):
        warnings.warn(
            f"calibrate: {int(off_path.sum())} measurement(s) (first: "
            f"{np.flatnonzero(off_path)[:5].tolist()}) were fitted on another branch than the "
            "fitted model reaches along the path: the model snaps elsewhere than the robot "
            "did (near a fold, or the order of the measurements is not the order they were "
            "taken in).",
            stacklevel=2,
        )
    all_solutions = held
    count = rows.size * (3 if measured_R is None else 6)
    stats = _statistics(pmap, z, r, J, count, float(rcond), float(identifiability_floor) / _UNIT)
    _warn_identifiability(pmap.names, stats)
    # Unidentifiable parameters go back to their initial values: the damped steps barely
    # move them, but what they moved to would mean nothing.
    z = jnp.where(jnp.asarray(stats["identifiable"]), z, z0)
    predicted, frames, reg, model = _observe(problem, z, all_solutions)
    values = np.asarray(pmap.values(z), dtype=float)
    values = np.where(stats["identifiable"], values, np.nan)
    residuals = measured - np.asarray(predicted)
    errors = np.linalg.norm(residuals, axis=1)
    initial_residuals = measured - np.asarray(initial_predicted)
    orientation_errors = None
    if measured_R is not None:
        relative = np.swapaxes(np.asarray(frames), -1, -2) @ measured_R
        orientation_errors = np.linalg.norm(np.asarray(rotation_vector(relative)), axis=1)
    unstable = np.flatnonzero(used & ~np.asarray(all_solutions.stable))
    if unstable.size:
        warnings.warn(
            f"calibrate: {unstable.size} measurement(s) (first: {unstable[:5].tolist()}) sit on "
            "an unstable equilibrium of the fitted model: a robot would have snapped there. "
            "Check the measurement order (path=True expects the order they were taken in).",
            stacklevel=2,
        )
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e[used] ** 2, axis=1))))  # noqa: E731
    converged = bool(terminated) and result == optx.RESULTS.successful
    if converged:
        message = "converged"
    elif result == optx.RESULTS.successful:
        message = f"stopped after {int(max_iterations)} iterations without meeting the tolerance"
    else:
        message = optx.RESULTS[result]
    return Calibration(
        robot=model.robot,
        registration=reg,
        rotation_offset=model.rotation_offset,
        translation_offset=model.translation_offset,
        tip_offset=model.tip_offset,
        values=values,
        initial_values=np.asarray(pmap.values(z0), dtype=float),
        standard_errors=np.where(stats["identifiable"], stats["standard_errors"], np.nan),
        identifiable=stats["identifiable"],
        covariance=stats["covariance"],
        correlation=stats["correlation"],
        singular_values=stats["singular_values"],
        sigma=float(stats["sigma"]),
        measured=measured,
        predicted=np.asarray(predicted),
        residuals=residuals,
        errors=errors,
        orientation_errors=orientation_errors,
        rms_error=rms(residuals),
        max_error=float(np.max(errors[used])),
        initial_residuals=initial_residuals,
        initial_rms_error=rms(initial_residuals),
        used=used,
        solutions=all_solutions,
        tip_mass=model.tip_mass,
        names=pmap.names,
        units=tuple(p.unit for p in pmap.parameters),
        converged=bool(converged),
        message=message,
        num_iterations=iterations,
        num_branch_updates=updates,
        time_s=time.perf_counter() - started,
        path=bool(path),
        options=options,
    )
