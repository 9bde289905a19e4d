r"""A throughput path for many actuations of one robot: [`solve_batch`][].

`jax.vmap(solve)` is correct but slow on CPUs, for two reasons that are about how the
work is laid out rather than how much there is (measured in `benchmarks/README.md`):

1. **Lockstep Newton.** Under `vmap` a while loop runs until its slowest element is done,
   so the few configurations near a snap (2--3 % of random ones) drag every element to
   `max_steps`. Here the batch runs a short masked Newton loop (`newton_steps`, about
   twice the median count), and only the elements that did not converge, or converged to
   an unstable equilibrium, are gathered and re-solved by [`solve`][] itself.
2. **Array layout.** The per-tube vectors of `solve` become `(batch, tubes)` arrays under
   `vmap`, with the few tubes as the contiguous axis, and the forward-mode Jacobian adds
   the `n` tangent directions as another short axis. Here every per-tube quantity and
   every tangent is its own scalar in the traced code, so under `vmap` each is one
   contiguous `(batch,)` array (structure of arrays) that XLA vectorises across
   configurations.

**Same discrete problem.** The vector field, the sections, the Runge--Kutta tableau and
step count of [`FixedSteps`][], the torsionally rigid initial guess and the tolerances
are those of [`solve`][], so a converged element has the same equilibrium to within the
Newton tolerance, and the fallback makes the set of equilibria returned the one that
`jax.vmap(solve)` returns. The Jacobian of the residual is the exact derivative of the
discrete integration: the variational equations $\dot Y = \partial_y f\,Y$, $Y =
\partial y/\partial\zeta$, are stepped with the same tableau alongside the state (for an
explicit Runge--Kutta method that is the derivative of the scheme itself).

**Stability** is the conjugate-point test of [`Solution`][]: the focal determinant
$\mu(\ell) = \det\partial r(\ell)/\partial\zeta$ at $\ell = 0$ and at every step end
(the points `solve` saves), its minimum being `stability_margin` (see `_stability`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Bool, Float, Int
from ._integrator import FixedSteps
from ._robot import Robot, actuation_is_valid
from ._shooting import base_twist, stacked_sections
from ._solution import RESULTS
from ._vector_field import SectionData, precurvature_at


class BatchSolution(eqx.Module):
    r"""What [`solve_batch`][] returns: the tip pose and base quantities of every
    configuration (not the whole backbone, so that $10^5$ solutions stay small).

    **Attributes** (leading axis: the batch; `n` tubes):

    - `tip_position`: `(batch, 3)`, m. `tip_rotation`: `(batch, 3, 3)`, body axes as
      columns, in world coordinates.
    - `base_torque`: `(batch, n)`, N m. `base_twist_rate`: `(batch, n)`, 1/m (a row is a
      warm start for [`solve`][], which gives the whole backbone).
    - `energy`: `(batch,)`, J. `residual`: `(batch, n)`, the tube-end conditions, 1/m.
    - `converged`, `result`, `num_steps`, `stable`, `stability_margin`: as in
      [`Solution`][] (`num_steps` counts the fast pass's Newton steps, or the fallback's).
    - `start`: `(batch,)` int, which start of `solve`'s branch choice gave the
      equilibrium (0: the rigid guess at the given rotation; see `branch` in [`solve`][]).

    Failed elements have NaN geometry, as in [`Solution`][].
    """

    tip_position: Float[Array, "batch 3"]
    tip_rotation: Float[Array, "batch 3 3"]
    base_torque: Float[Array, "batch tubes"]
    base_twist_rate: Float[Array, "batch tubes"]
    energy: Float[Array, " batch"]
    residual: Float[Array, "batch tubes"]
    converged: Bool[Array, " batch"]
    result: RESULTS
    num_steps: Int[Array, " batch"]
    stable: Bool[Array, " batch"]
    stability_margin: Float[Array, " batch"]
    start: Int[Array, " batch"]


# --- explicit Runge-Kutta on pytrees of scalars -----------------------------------------


def _tableau(integrator: FixedSteps):
    tableau = integrator.solver.tableau
    c = np.concatenate([[0.0], np.asarray(tableau.c)])
    b = np.asarray(tableau.b_sol)
    a_lower = [np.asarray(a) for a in tableau.a_lower]
    stages = len(b)
    # FSAL: the last stage only feeds the next step (zero weight), as in FixedSteps.
    while stages > 1 and b[stages - 1] == 0.0:
        stages -= 1
    return c, b[:stages], a_lower, stages


def _combine(y, h, ks, coefficients):
    """$y + h\\sum_j c_j k_j$, skipping zero coefficients (a static fact)."""
    terms = [(float(c), k) for c, k in zip(coefficients, ks) if float(c) != 0.0]
    if not terms:
        return y
    return jax.tree.map(
        lambda y_leaf, *k_leaves: y_leaf + h * sum(c * k for (c, _), k in zip(terms, k_leaves)),
        y,
        *[k for _, k in terms],
    )


def _integrate(integrator: FixedSteps, field, y0, secs, active, observe=None, acc0=None):
    """Step `field(t, y, section)` (with `t` in [0, 1] on each section) over all sections.

    `observe(y, acc)` is folded over the state after every step; returns `(y, acc)`.
    `active`: `(sections,)` bool, not batched: False for a section that has zero length in
    every element of the batch, which is then skipped (integrating it would leave `y` and
    `acc` exactly as they are, but cost all of its steps; fully overlapping tubes give two
    such sections out of three).
    """
    c, b, a_lower, stages = _tableau(integrator)
    steps = integrator.steps
    h = 1.0 / steps

    def section_body(carry, section_active):
        section, on = section_active

        def step(k, carry):
            y, acc = carry
            t = k * h
            ks = []
            for stage in range(stages):
                y_stage = y if stage == 0 else _combine(y, h, ks, a_lower[stage - 1])
                ks.append(field(t + c[stage] * h, y_stage, section))
            y = _combine(y, h, ks, b)
            return y, (acc if observe is None else observe(y, acc))

        run = lambda c: jax.lax.fori_loop(0, steps, step, c)  # noqa: E731
        return jax.lax.cond(on, run, lambda c: c, carry), None

    # Per-tube columns, so that under vmap each is a contiguous (batch,) array.
    n = secs.present.shape[-1]
    columns = _SectionColumns(
        lower=secs.lower,
        upper=secs.upper,
        present=[secs.present[:, i] for i in range(n)],
        kappa=[secs.kappa[:, i] for i in range(n)],
        tau=[secs.tau[:, i] for i in range(n)],
    )
    (y, acc), _ = jax.lax.scan(section_body, (y0, acc0), (columns, active))
    return y, acc


class _SectionColumns(eqx.Module):
    lower: Array
    upper: Array
    present: list
    kappa: list
    tau: list


# --- small dense linear algebra on lists of scalars -------------------------------------


def _det(a):
    n = len(a)
    if n == 1:
        return a[0][0]
    if n == 2:
        return a[0][0] * a[1][1] - a[0][1] * a[1][0]
    if n == 3:
        return (
            a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
        )
    return _eliminate(a, None)[1]


def _eliminate(a, rhs):
    """Gaussian elimination with partial pivoting, unrolled: `(x, det)` for `a x = rhs`."""
    n = len(a)
    a = [list(row) for row in a]
    rhs = None if rhs is None else list(rhs)
    sign = jnp.ones_like(a[0][0])
    for k in range(n):
        for i in range(k + 1, n):
            swap = jnp.abs(a[i][k]) > jnp.abs(a[k][k])
            a[k], a[i] = (
                [jnp.where(swap, x, y) for x, y in zip(a[i], a[k])],
                [jnp.where(swap, y, x) for x, y in zip(a[i], a[k])],
            )
            if rhs is not None:
                rhs[k], rhs[i] = jnp.where(swap, rhs[i], rhs[k]), jnp.where(swap, rhs[k], rhs[i])
            sign = jnp.where(swap, -sign, sign)
        for i in range(k + 1, n):
            factor = a[i][k] / a[k][k]
            a[i] = [a[i][j] - factor * a[k][j] for j in range(n)]
            if rhs is not None:
                rhs[i] = rhs[i] - factor * rhs[k]
    det = sign
    for k in range(n):
        det = det * a[k][k]
    if rhs is None:
        return None, det
    x = [None] * n
    for k in reversed(range(n)):
        acc = rhs[k] - sum(a[k][j] * x[j] for j in range(k + 1, n))
        x[k] = acc / a[k][k]
    return x, det


# --- the field, with each tube's quantities as separate scalars -------------------------


class _Field:
    """The shooting field of `_vector_field` written on per-tube scalars."""

    def __init__(self, robot: Robot, translation):
        self.robot = robot
        self.translation = translation
        self.n = robot.num_tubes
        self.EI = [t.bending_stiffness for t in robot.tubes]
        self.GJ = [t.torsional_stiffness for t in robot.tubes]
        self.constant = all(t.precurvature.is_piecewise_constant for t in robot.tubes)

    def precurvature(self, t, section):
        length = section.upper - section.lower
        if self.constant:
            return section.present, section.kappa, section.tau, length
        full = SectionData(
            lower=section.lower,
            upper=section.upper,
            present=jnp.stack(section.present),
            kappa=jnp.stack(section.kappa),
            tau=jnp.stack(section.tau),
        )
        kappa, tau = precurvature_at(self.robot, self.translation, section.lower + t * length, full)
        n = range(self.n)
        return section.present, [kappa[i] for i in n], [tau[i] for i in n], length

    def bending(self, present, kappa, cos, sin):
        n = range(self.n)
        # Normalised as in `_vector_field._bending` (keeps far Newton iterates finite).
        norm = [jax.lax.rsqrt(cos[i] ** 2 + sin[i] ** 2) for i in n]
        cos = [cos[i] * norm[i] for i in n]
        sin = [sin[i] * norm[i] for i in n]
        weight = [present[i] * self.EI[i] * kappa[i] for i in n]
        total = sum(present[i] * self.EI[i] for i in n)
        total = jnp.where(total > 0, total, jnp.ones_like(total))
        mx = sum(weight[i] * cos[i] for i in n) / total
        my = sum(weight[i] * sin[i] for i in n) / total
        ux = [cos[i] * mx + sin[i] * my for i in n]
        uy = [-sin[i] * mx + cos[i] * my for i in n]
        return ux, uy, weight

    def shooting(self, t, y, section, rigid=False):
        cos, sin, torque = y
        present, kappa, tau, length = self.precurvature(t, section)
        _, uy, weight = self.bending(present, kappa, cos, sin)
        n = range(self.n)
        if rigid:
            rate = [length * present[i] * tau[i] for i in n]
        else:
            rate = [length * present[i] * (tau[i] + torque[i] / self.GJ[i]) for i in n]
        return (
            [-sin[i] * rate[i] for i in n],
            [cos[i] * rate[i] for i in n],
            [-length * weight[i] * uy[i] for i in n],
        )

    def variational(self, t, y, section):
        """The shooting field and its action on the `n` tangents $\\partial y/\\partial\\zeta_j$."""
        state, tangents = y
        f, linear = jax.linearize(lambda q: self.shooting(t, q, section), state)
        return f, [linear(tangent) for tangent in tangents]

    def kinematics(self, t, y, section):
        r"""Backbone frame, position and energy density (as `_vector_field.full_field`)."""
        (cos, sin, torque), _, (rotation, _, _) = y
        present, kappa, tau, length = self.precurvature(t, section)
        ux, uy, _ = self.bending(present, kappa, cos, sin)
        n = range(self.n)
        u = (ux[0], uy[0], tau[0] + torque[0] / self.GJ[0])
        zero = jnp.zeros_like(u[0])
        hat = ((zero, -u[2], u[1]), (u[2], zero, -u[0]), (-u[1], u[0], zero))
        R = rotation
        dR = [
            [length * sum(R[r][k] * hat[k][col] for k in range(3)) for col in range(3)]
            for r in range(3)
        ]
        dp = [length * R[r][2] for r in range(3)]
        density = sum(
            present[i]
            * (
                0.5 * self.EI[i] * ((ux[i] - kappa[i]) ** 2 + uy[i] ** 2)
                + 0.5 * torque[i] ** 2 / self.GJ[i]
            )
            for i in n
        )
        return dR, dp, length * density

    def full(self, t, y, section):
        f, tangent_f = self.variational(t, y[:2], section)
        return f, tangent_f, self.kinematics(t, y, section)


def _start(field: _Field, robot, rotation, translation, zeta):
    """State and tangents at s = 0 for base twist rates `zeta` (a list of scalars)."""
    n = range(field.n)
    psi0 = base_twist(robot, rotation, translation, jnp.stack(zeta))
    cos = [jnp.cos(psi0[i]) for i in n]
    sin = [jnp.sin(psi0[i]) for i in n]
    state = (cos, sin, [field.GJ[i] * zeta[i] for i in n])
    zero = jnp.zeros_like(zeta[0])
    # d psi0_i / d zeta_j = -beta_i delta_ij (the transmission's twist).
    tangents = [
        (
            [sin[i] * translation[i] if i == j else zero for i in n],
            [-cos[i] * translation[i] if i == j else zero for i in n],
            [field.GJ[i] + zero if i == j else zero for i in n],
        )
        for j in n
    ]
    return psi0, state, tangents


def _residual_jacobian(field, tangents_end, torque_end):
    n = range(field.n)
    r = [torque_end[i] / field.GJ[i] for i in n]
    jac = [[tangents_end[j][2][i] / field.GJ[i] for j in n] for i in n]
    return r, jac


def _prepare(robot, rotation, translation):
    dtype = jnp.result_type(float)
    rotation = jnp.asarray(rotation, dtype)
    translation = jnp.asarray(translation, dtype)
    valid = actuation_is_valid(robot, rotation, translation)
    # An invalid actuation runs with a harmless stand-in and is flagged (as in `solve`).
    translation = jnp.where(valid, translation, jnp.zeros_like(translation))
    rotation = jnp.where(valid, rotation, jnp.zeros_like(rotation))
    return valid, rotation, translation, stacked_sections(robot, translation)


def _guess_one(robot, rotation, translation, shift, integrator, active):
    """The torsionally rigid first-order guess of `_shooting.rigid_guess`, at the base
    rotation `rotation + shift` (the retry starts of `solve`'s branch choice)."""
    _, rotation, translation, secs = _prepare(robot, rotation, translation)
    field = _Field(robot, translation)
    zero = jnp.zeros((), rotation.dtype)
    n = range(field.n)
    _, state, _ = _start(field, robot, rotation + shift, translation, [zero for _ in n])
    end, _ = _integrate(
        integrator, lambda t, y, sec: field.shooting(t, y, sec, rigid=True), state, secs, active
    )
    return jnp.stack([-end[2][i] / field.GJ[i] for i in n])


def _newton_one(robot, rotation, translation, zeta, steps, integrator, rtol, atol, active):
    """At most `steps` undamped Newton steps from `zeta` (those of `optimistix.Newton`).

    Newton's method is memoryless, so a run continued from where a shorter one stopped is
    the same as one long run: the batch is solved in short passes and only the elements
    still running are carried into the next one. Returns `(zeta, done, count)`.
    """
    _, rotation, translation, secs = _prepare(robot, rotation, translation)
    field = _Field(robot, translation)
    n = range(field.n)

    def residual_jacobian(zeta):
        _, state, tangents = _start(field, robot, rotation, translation, zeta)
        (end, tangents_end), _ = _integrate(
            integrator, field.variational, (state, tangents), secs, active
        )
        return _residual_jacobian(field, tangents_end, end[2])

    def cond(carry):
        k, _, done, _ = carry
        return (k < steps) & ~done

    def body(carry):
        k, zeta, done, count = carry
        r, jac = residual_jacobian(zeta)
        delta, _ = _eliminate(jac, r)
        new = [zeta[i] - delta[i] for i in n]
        finite = jnp.all(jnp.isfinite(jnp.stack(new)))
        small = jnp.all(jnp.stack([jnp.abs(delta[i]) < atol + rtol * jnp.abs(new[i]) for i in n]))
        zeta = [jnp.where(done, zeta[i], new[i]) for i in n]
        return k + 1, zeta, done | small | ~finite, count + jnp.where(done, 0, 1)

    init = (jnp.zeros((), int), [zeta[i] for i in n], jnp.zeros((), bool), jnp.zeros((), int))
    _, zeta, done, count = jax.lax.while_loop(cond, body, init)
    return jnp.stack(zeta), done, count


def _final_one(robot, rotation, translation, zeta, done, count, integrator, rtol, atol, active):
    """Residual, focal determinants, tip pose and energy at the root `zeta`."""
    valid, rotation, translation, secs = _prepare(robot, rotation, translation)
    field = _Field(robot, translation)
    n = range(field.n)
    zero = jnp.zeros((), rotation.dtype)
    psi0, state, tangents = _start(field, robot, rotation, translation, [zeta[i] for i in n])
    c0, s0 = jnp.cos(psi0[0]), jnp.sin(psi0[0])
    rotation0 = [[c0, -s0, zero], [s0, c0, zero], [zero, zero, zero + 1]]
    kin0 = (rotation0, [zero, zero, zero], zero)

    def observe(y, margin):
        jac = [[y[1][j][2][i] / field.GJ[i] for j in n] for i in n]
        return jnp.minimum(margin, _det(jac))

    (end, _, (R, p, energy)), margin = _integrate(
        integrator, field.full, (state, tangents, kin0), secs, active, observe, zero + 1
    )
    residual = jnp.stack([end[2][i] / field.GJ[i] for i in n])
    GJ = robot.torsional_stiffness
    energy = energy + jnp.sum(0.5 * GJ * zeta**2 * (-translation))
    tip_position = jnp.stack(p)
    finite = jnp.all(jnp.isfinite(residual)) & jnp.all(jnp.isfinite(tip_position))
    small = jnp.max(jnp.abs(residual)) <= 100 * (atol + rtol * jnp.max(jnp.abs(zeta)))
    result = RESULTS.where(done, RESULTS.successful, RESULTS.max_steps_reached)
    result = RESULTS.where(
        (result == RESULTS.successful) & ~(finite & small), RESULTS.residual_too_large, result
    )
    result = RESULTS.where(valid, result, RESULTS.invalid_actuation)
    converged = result == RESULTS.successful
    nan_unless = lambda x: jnp.where(converged, x, jnp.nan)  # noqa: E731
    return BatchSolution(
        tip_position=nan_unless(tip_position),
        tip_rotation=nan_unless(jnp.stack([jnp.stack(row) for row in R])),
        base_torque=nan_unless(GJ * zeta),
        base_twist_rate=nan_unless(zeta),
        energy=nan_unless(energy),
        residual=jnp.where(valid, residual, jnp.nan),
        converged=converged,
        result=result,
        num_steps=count,
        stable=converged & (margin > 0),
        stability_margin=nan_unless(margin),
        start=jnp.zeros((), int),
    )


def _active(robot, rotations, translations):
    """Which sections have non-zero length in some element of the batch (not batched)."""
    secs = jax.vmap(lambda a, b: _prepare(robot, a, b)[3])(rotations, translations)
    return jnp.any(secs.upper > secs.lower, axis=0)


@eqx.filter_jit
def _guess_batch(robot, rotations, translations, shift, integrator):
    active = _active(robot, rotations, translations)
    return jax.vmap(lambda a, b: _guess_one(robot, a, b, shift, integrator, active))(
        rotations, translations
    )


@eqx.filter_jit
def _newton_batch(robot, rotations, translations, zeta, steps, integrator, rtol, atol):
    active = _active(robot, rotations, translations)
    return jax.vmap(
        lambda a, b, z: _newton_one(robot, a, b, z, steps, integrator, rtol, atol, active)
    )(rotations, translations, zeta)


@eqx.filter_jit
def _final_batch(robot, rotations, translations, zeta, done, count, integrator, rtol, atol):
    active = _active(robot, rotations, translations)
    return jax.vmap(
        lambda a, b, z, d, c: _final_one(robot, a, b, z, d, c, integrator, rtol, atol, active)
    )(rotations, translations, zeta, done, count)


@eqx.filter_jit
def _merge(full, part, index, take):
    """`full[index] = where(take, part, full[index])`, row by row (fixed shapes)."""

    def merge(f, p):
        keep = take.reshape(take.shape + (1,) * (p.ndim - 1))
        return f.at[index].set(jnp.where(keep, p, f[index]))

    return jax.tree.map(merge, full, part)


def _groups(index: np.ndarray, size: int):
    """`index` in groups of exactly `size`, the last one padded by repeating its first entry
    (repeats do the same work twice and write the same values)."""
    for k in range(0, index.size, size):
        part = index[k : k + size]
        yield np.concatenate([part, np.full(size - part.size, part[0])])


class _Runner:
    """The host-side loop of `solve_batch` for one robot and one set of options."""

    def __init__(self, robot, integrator, rtol, atol, newton_steps, max_steps, bucket):
        self.robot, self.integrator = robot, integrator
        self.rtol, self.atol = rtol, atol
        self.newton_steps, self.max_steps, self.bucket = newton_steps, max_steps, bucket

    def solve(self, a, b, shift):
        """Newton from the rigid guess at `rotation + shift`: `newton_steps` for all, then
        the rest of `max_steps` for the elements still running, gathered."""
        robot, integ, rtol, atol = self.robot, self.integrator, self.rtol, self.atol
        zeta = _guess_batch(robot, a, b, shift, integ)
        first = jnp.asarray(min(self.newton_steps, self.max_steps))
        zeta, done, count = _newton_batch(robot, a, b, zeta, first, integ, rtol, atol)
        rest = self.max_steps - min(self.newton_steps, self.max_steps)
        running = np.flatnonzero(~np.asarray(done))
        if rest > 0 and running.size:
            for g in _groups(running, self.bucket):
                z, d, c = _newton_batch(
                    robot, a[g], b[g], zeta[g], jnp.asarray(rest), integ, rtol, atol
                )
                take = jnp.ones(g.shape, bool)
                zeta, done, count = _merge(
                    (zeta, done, count), (z, d, count[g] + c), jnp.asarray(g), take
                )
        return _final_batch(robot, a, b, zeta, done, count, integ, rtol, atol)

    def solve_stable(self, a, b, shifts, valid_rows):
        """`solve`'s branch choice: the first start whose equilibrium is stable, else the
        first that converged (see `_solve._choose_branch`)."""
        best = self.solve(a, b, jnp.zeros(a.shape[1], a.dtype))
        ok = np.array(best.converged)
        good = ok & np.array(best.stable)
        valid = np.asarray(best.result != RESULTS.invalid_actuation) & valid_rows
        for k, shift in enumerate(shifts, start=1):
            pending = np.flatnonzero(valid & ~good)
            if not pending.size:
                break
            for g in _groups(pending, self.bucket):
                trial = self.solve(a[g], b[g], jnp.asarray(shift, a.dtype))
                trial = eqx.tree_at(lambda t: t.start, trial, jnp.full(g.shape, k))
                conv = np.asarray(trial.converged)
                stab = conv & np.asarray(trial.stable)
                take = conv & (stab | ~ok[g])
                best = _merge(best, trial, jnp.asarray(g), jnp.asarray(take))
                ok[g] |= conv
                good[g] |= stab
        return best


def _place(tree, sharding):
    if sharding is None:
        return tree
    return jax.tree.map(
        lambda x: jax.device_put(x, sharding) if eqx.is_array(x) else x,
        tree,
    )


def solve_batch(
    robot: Robot,
    rotations: ArrayLike,
    translations: ArrayLike | None = None,
    *,
    integrator: FixedSteps = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    newton_steps: int = 12,
    max_steps: int = 40,
    branch: str = "stable",
    chunk_size: int = 1024,
    devices=None,
    progress: bool = False,
    progress_label: str = "solve_batch",
) -> BatchSolution:
    r"""Solve many actuations of one robot; the fast path for workspaces and benchmarks.

    Gives the same equilibria as `jax.vmap(cj.solve)` (same discretisation, tolerances,
    initial guess and branch choice), several times faster: a masked Newton loop of at
    most `newton_steps` steps in a structure-of-arrays layout, then [`solve`][] on the
    elements that need more (not converged, or unstable with `branch="stable"`). See the
    module docstring for why, and `benchmarks/README.md` for figures.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `rotations`: `(batch, n)` base rotations, rad. `translations`: `(batch, n)`, m, or
      `None` for all zero (or one `(n,)` row for every element).
    - `integrator`: a [`FixedSteps`][] (the default chooses its steps from the robot as
      in [`solve`][]).
    - `rtol`, `atol`, `max_steps`, `branch`: as in [`solve`][] (`max_steps` and `branch`
      are used by the fallback).
    - `newton_steps`: Newton steps in the fast pass before an element falls back.
    - `chunk_size`: configurations per compiled call (memory stays bounded; the last
      chunk is padded, so one compilation serves every batch size).
    - `devices`: devices to shard each chunk over (`jax.sharding.NamedSharding` on a 1-D
      mesh); default all local devices of the default backend. With one device nothing
      is sharded. `chunk_size` is rounded up to a multiple of their number.
    - `progress`: show a progress bar (tqdm, in solves, updated once per chunk);
      `progress_label` is its description.

    **Returns:** a [`BatchSolution`][] (NumPy-backed JAX arrays on the host side of the
    loop; read `converged` and `result` per element, nothing is raised).

    This is a host-side loop over compiled chunks: call it outside `jit`, and use
    [`solve`][] (under `vmap`) for derivatives.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"solve_batch: `robot` must be a cj.Robot; got {type(robot).__name__}.")
    if not isinstance(integrator, FixedSteps):
        raise ValueError(
            "solve_batch: `integrator` must be a cj.FixedSteps (fixed steps are what make "
            f"the batch fast); got {type(integrator).__name__}. Use jax.vmap(cj.solve) "
            "for other integrators."
        )
    if branch not in ("stable", "nearest"):
        raise ValueError(f"solve_batch: `branch` must be 'stable' or 'nearest'; got {branch!r}.")
    if int(newton_steps) < 1 or int(chunk_size) < 1:
        raise ValueError("solve_batch: `newton_steps` and `chunk_size` must be >= 1.")
    n = robot.num_tubes
    dtype = jnp.result_type(float)
    rotations = np.asarray(rotations, dtype=dtype)
    if rotations.ndim != 2 or rotations.shape[1] != n:
        raise ValueError(
            f"solve_batch: `rotations` must have shape (batch, {n}), one column per tube "
            f"(innermost first); got shape {rotations.shape}."
        )
    batch = rotations.shape[0]
    if translations is None:
        translations = np.zeros((batch, n), dtype)
    translations = np.asarray(translations, dtype=dtype)
    if translations.shape == (n,):
        translations = np.broadcast_to(translations, (batch, n))
    if translations.shape != (batch, n):
        raise ValueError(
            f"solve_batch: `translations` must have shape ({batch}, {n}) like `rotations`, "
            f"or ({n},); got shape {translations.shape}."
        )
    integrator = integrator.for_robot(robot)
    from ._solve import _default_tolerance

    rtol = _default_tolerance(dtype) if rtol is None else float(rtol)
    atol = _default_tolerance(dtype) if atol is None else float(atol)

    devices = list(jax.local_devices() if devices is None else devices)
    sharding = None
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(
            np.asarray(devices), ("batch",), axis_types=(jax.sharding.AxisType.Auto,)
        )
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        robot = _place(robot, replicated)
    chunk = int(min(chunk_size, max(batch, 1)))
    chunk = -(-chunk // len(devices)) * len(devices)
    # Elements that need more Newton steps or another start are gathered into groups of a
    # fixed size (one compilation), padded by repetition.
    bucket = chunk if chunk <= 256 else -(-chunk // 8)
    bucket = -(-bucket // len(devices)) * len(devices)

    runner = _Runner(robot, integrator, rtol, atol, int(newton_steps), int(max_steps), bucket)
    from ._solve import retry_shifts

    shifts = retry_shifts(n, dtype) if branch == "stable" else np.zeros((0, n), dtype)
    from tqdm.auto import tqdm

    pieces = []
    with tqdm(total=batch, unit="solve", disable=not progress, desc=progress_label) as bar:
        for start in range(0, max(batch, 1), chunk):
            count = min(start + chunk, batch) - start
            index = np.minimum(np.arange(start, start + chunk), max(batch - 1, 0))
            a = _place(jnp.asarray(rotations[index]), sharding)
            b = _place(jnp.asarray(translations[index]), sharding)
            out = runner.solve_stable(a, b, shifts, np.arange(chunk) < count)
            pieces.append(jax.tree.map(lambda x, m=count: x[:m], out))
            bar.update(max(count, 0))
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:batch], *pieces)
