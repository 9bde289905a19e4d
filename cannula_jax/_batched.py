r"""A throughput path for many actuations of one robot: [`solve_batch`][].

`jax.vmap(solve)` is correct but slow on CPUs, for reasons that are about how the work is
laid out rather than how much there is (measured in `benchmarks/README.md`):

1. **Lockstep Newton.** Under `vmap` a while loop runs until its slowest element is done:
   the few configurations near a snap, which need 20--40 Newton steps or several starts
   of the branch choice (up to 13 starts of up to 40 steps), hold every element of the
   batch for as long. Here a chunk keeps a fixed number of *lanes* (128 on a CPU): each
   lane holds one configuration and goes through its starts in order, one Newton step per
   iteration; when the configuration is done (first stable equilibrium, or last start)
   the lane takes the next one of the chunk. Every iteration is useful work in nearly
   every lane, inside one `lax.while_loop`, with no host round trips.
2. **Array layout.** The per-tube vectors of `solve` become `(batch, tubes)` arrays under
   `vmap`, with the few tubes as the contiguous axis, and the forward-mode Jacobian adds
   the `n` tangent directions as another short axis. Here every per-tube quantity and
   every tangent is its own scalar in the traced code, so each is one contiguous
   `(lanes,)` array (structure of arrays) that XLA vectorises across configurations.
3. **Sections of zero length** (tubes ending together, e.g. all three of the paper's
   robot) are skipped by a `lax.cond` on a flag of the whole chunk.
4. **Starts without integration.** The rigid guess of every start comes from two `n x n`
   coefficient matrices integrated once per configuration (`_guess_coefficients`).

**Same discrete problem.** The vector field, the sections, the Runge--Kutta tableau and
step count of [`FixedSteps`][], the torsionally rigid initial guess, the starts and the
tolerances are those of [`solve`][], so a converged element has the same equilibrium to
within the Newton tolerance. The Jacobian of the residual is the exact derivative of the
discrete integration: the variational equations $\dot Y = \partial_y f\,Y$, $Y =
\partial y/\partial\zeta$, are stepped with the same tableau alongside the state (for an
explicit Runge--Kutta method that is the derivative of the scheme itself).

**Stability** is the conjugate-point test of [`Solution`][]: the focal determinant
$\mu(\ell) = \det\partial r(\ell)/\partial\zeta$ at $\ell = 0$ and at every step end
(the points `solve` saves), its minimum being `stability_margin` (see `_stability`). The
variational equations of each Newton step are those of the test, so a lane knows the
margin at its iterate for free and decides on the next start without another pass; the
margin reported is recomputed at the root.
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


def _guess_coefficients(robot, translation, secs, integrator, active):
    r"""The torsionally rigid guess of `_shooting.rigid_guess` for every base rotation.

    With rigid tubes $\psi_i(s) = \psi_i(0) + \phi_i(s)$, $\phi_i = \int_0^s \tau_i$, and
    $u_{iy} = \sum_j (w_j/W)\sin(\psi_j - \psi_i)$ ($w_j = E_jI_j\kappa_j$ over the tubes
    present, $W = \sum E_jI_j$), so the guess
    $\zeta^{(0)}_i = \frac{1}{G_iJ_i}\int w_i\,u_{iy}\,ds$ is

    $$\zeta^{(0)}_i = \sum_j A_{ij}\sin\Delta_{ji} + B_{ij}\cos\Delta_{ji},\qquad
    \Delta_{ji} = \psi_j(0) - \psi_i(0),$$

    $$A_{ij} = \int \frac{w_iw_j}{W\,G_iJ_i}\cos(\phi_j - \phi_i)\,ds,\qquad
    B_{ij} = \int \frac{w_iw_j}{W\,G_iJ_i}\sin(\phi_j - \phi_i)\,ds .$$

    $A, B$ depend on the translation only: one integration gives the guess of every start
    of the branch choice (the same integral as the rigid field's, stepped with the same
    tableau; without torsion the integrand is constant on a section and both are exact).
    """
    field = _Field(robot, translation)
    n = range(field.n)

    def f(t, y, section):
        (c, s), _ = y
        present, kappa, tau, length = field.precurvature(t, section)
        norm = [jax.lax.rsqrt(c[i] ** 2 + s[i] ** 2) for i in n]
        c = [c[i] * norm[i] for i in n]
        s = [s[i] * norm[i] for i in n]
        rate = [length * present[i] * tau[i] for i in n]
        weight = [present[i] * field.EI[i] * kappa[i] for i in n]
        total = sum(present[i] * field.EI[i] for i in n)
        total = jnp.where(total > 0, total, jnp.ones_like(total))
        scale = [[length * weight[i] * weight[j] / (total * field.GJ[i]) for j in n] for i in n]
        dA = [[scale[i][j] * (c[j] * c[i] + s[j] * s[i]) for j in n] for i in n]
        dB = [[scale[i][j] * (s[j] * c[i] - c[j] * s[i]) for j in n] for i in n]
        return ([-s[i] * rate[i] for i in n], [c[i] * rate[i] for i in n]), (dA, dB)

    zero = jnp.zeros((), translation.dtype)
    y0 = (([zero + 1 for _ in n], [zero for _ in n]), ([[zero] * field.n] * field.n,) * 2)
    (_, (A, B)), _ = _integrate(integrator, f, y0, secs, active)
    return jnp.array(A), jnp.array(B)


def _guess(robot, rotation, translation, A, B):
    """The rigid guess at base rotation `rotation` from the coefficients `A`, `B`."""
    psi0 = base_twist(robot, rotation, translation, jnp.zeros_like(rotation))
    delta = psi0[None, :] - psi0[:, None]  # delta[i, j] = psi_j(0) - psi_i(0)
    return jnp.sum(A * jnp.sin(delta) + B * jnp.cos(delta), axis=1)


def _newton_step(robot, rotation, translation, secs, zeta, integrator, rtol, atol, active):
    """One undamped Newton step (that of `optimistix.Newton`) from `zeta`, and the focal
    determinant's minimum at `zeta` (the stability margin there: the variational equations
    that give the Jacobian are those of the conjugate-point test)."""
    field = _Field(robot, translation)
    n = range(field.n)
    _, state, tangents = _start(field, robot, rotation, translation, [zeta[i] for i in n])

    def observe(y, margin):
        jac = [[y[1][j][2][i] / field.GJ[i] for j in n] for i in n]
        return jnp.minimum(margin, _det(jac))

    one = jnp.ones((), zeta.dtype)
    (end, tangents_end), margin = _integrate(
        integrator, field.variational, (state, tangents), secs, active, observe, one
    )
    r, jac = _residual_jacobian(field, tangents_end, end[2])
    delta, _ = _eliminate(jac, r)
    new = jnp.stack([zeta[i] - delta[i] for i in n])
    finite = jnp.all(jnp.isfinite(new))
    small = jnp.all(jnp.stack([jnp.abs(delta[i]) < atol + rtol * jnp.abs(new[i]) for i in n]))
    return new, small, finite, margin


def _take(tree, index):
    return jax.tree.map(lambda x: x[index], tree)


def _lanes(robot, rotations, translations, real, shifts, integrator, rtol, atol, max_steps, lanes):
    r"""Newton with the branch choice of `solve` for a chunk, on a fixed set of lanes.

    Each lane holds one configuration and runs its starts in order (the rigid guess at the
    given rotation, then at each of `shifts`), one Newton step per iteration for every lane.
    A start ends when its step is small (converged), not finite, or after `max_steps`
    steps; the configuration is done at its first stable equilibrium or after its last
    start, and its lane takes the next configuration of the chunk. So every iteration does
    useful work in (nearly) every lane: nobody waits for the slowest element, as they do in
    `vmap` of a while loop, and there is no host round trip. Returns, per configuration, the
    twist rates chosen (the first stable equilibrium, else the first converged), whether any
    start converged, the start, and the Newton steps of all starts.
    """
    N = rotations.shape[0]
    K = shifts.shape[0]
    dtype = rotations.dtype
    valid, rot, trans, secs = jax.vmap(lambda a, b: _prepare(robot, a, b))(rotations, translations)
    valid = valid & real
    active = jnp.any(secs.upper > secs.lower, axis=0)
    A, B = jax.vmap(lambda b, sec: _guess_coefficients(robot, b, sec, integrator, active))(
        trans, secs
    )
    order = jnp.nonzero(valid, size=N, fill_value=N)[0]
    todo = jnp.sum(valid)

    # The guesses of every start, (N, K, n): cheaper up front than per lane and iteration.
    table = jax.vmap(
        lambda a, b, Ae, Be: jax.vmap(lambda s: _guess(robot, a + s, b, Ae, Be))(shifts)
    )(rot, trans, A, B)

    def guesses(e, k):
        return table[jnp.minimum(e, N - 1), k]

    def fetch(slot):
        return jnp.where(slot < todo, order[jnp.minimum(slot, N - 1)], N)

    newton = jax.vmap(
        lambda a, b, sec, z: _newton_step(robot, a, b, sec, z, integrator, rtol, atol, active)
    )
    slots = jnp.arange(lanes)
    e = fetch(slots)
    zero_i = jnp.zeros(lanes, int)
    lane = dict(
        e=e,
        k=zero_i,
        it=zero_i,
        zeta=guesses(e, zero_i),
        best=jnp.zeros((lanes, rotations.shape[1]), dtype),
        kind=zero_i,  # 0 nothing converged yet, 1 converged but unstable, 2 stable
        start=zero_i,
        count=zero_i,
    )
    record = dict(
        best=jnp.zeros_like(rotations),
        kind=jnp.zeros(N, int),
        start=jnp.zeros(N, int),
        count=jnp.zeros(N, int),
    )
    carry0 = (lane, record, jnp.minimum(lanes, todo))

    def cond(carry):
        return jnp.any(carry[0]["e"] < N)

    def body(carry):
        lane, record, next_slot = carry
        e = lane["e"]
        busy = e < N
        ec = jnp.minimum(e, N - 1)
        new, small, finite, margin = newton(rot[ec], trans[ec], _take(secs, ec), lane["zeta"])
        it = lane["it"] + 1
        count = lane["count"] + busy
        converged = small & finite
        job_end = busy & (converged | ~finite | (it >= max_steps))
        stable = job_end & converged & (margin > 0)
        first = job_end & converged & ~(margin > 0) & (lane["kind"] == 0)
        keep = stable | first
        best = jnp.where(keep[:, None], new, lane["best"])
        kind = jnp.where(stable, 2, jnp.where(first, 1, lane["kind"]))
        start = jnp.where(keep, lane["k"], lane["start"])
        done = job_end & (stable | (lane["k"] >= K - 1))
        # Finished configurations leave their record (each is in one lane at a time).
        index = jnp.where(done, e, N)
        record = dict(
            best=record["best"].at[index].set(best, mode="drop"),
            kind=record["kind"].at[index].set(kind, mode="drop"),
            start=record["start"].at[index].set(start, mode="drop"),
            count=record["count"].at[index].set(count, mode="drop"),
        )
        # Free lanes take the next configurations; the others go on or take their next start.
        free = done | ~busy
        slot = next_slot + jnp.cumsum(free) - 1
        e = jnp.where(free, fetch(slot), e)
        k = jnp.where(free, 0, jnp.where(job_end, lane["k"] + 1, lane["k"]))
        restart = free | job_end
        zeta = jnp.where(restart[:, None], guesses(e, k), new)
        lane = dict(
            e=e,
            k=k,
            it=jnp.where(restart, 0, it),
            zeta=zeta,
            best=best,
            kind=jnp.where(free, 0, kind),
            start=jnp.where(free, 0, start),
            count=jnp.where(free, 0, count),
        )
        return lane, record, next_slot + jnp.sum(free)

    _, record, _ = jax.lax.while_loop(cond, body, carry0)
    return record["best"], record["kind"] > 0, record["start"], record["count"], active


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


def _chunk(robot, rotations, translations, real, shifts, integrator, rtol, atol, max_steps, lanes):
    """Solve one chunk: the lanes' Newton and branch choice, then the tip, energy and the
    exact stability margin at every root (dense over the chunk)."""
    zeta, done, start, count, active = _lanes(
        robot, rotations, translations, real, shifts, integrator, rtol, atol, max_steps, lanes
    )
    out = jax.vmap(
        lambda a, b, z, d, c: _final_one(robot, a, b, z, d, c, integrator, rtol, atol, active)
    )(rotations, translations, zeta, done, count)
    return eqx.tree_at(lambda t: t.start, out, start)


@eqx.filter_jit
def _solve_chunk(robot, rotations, translations, real, shifts, integrator, options, mesh):
    rtol, atol, max_steps, lanes = options
    run = lambda a, b, r: _chunk(  # noqa: E731
        robot, a, b, r, shifts, integrator, rtol, atol, max_steps, lanes
    )
    if mesh is None:
        return run(rotations, translations, real)
    # One independent set of lanes per device, each on its slice of the chunk.
    spec = jax.sharding.PartitionSpec("batch")
    return jax.shard_map(
        run, mesh=mesh, in_specs=(spec, spec, spec), out_specs=spec, check_vma=False
    )(rotations, translations, real)


def _place(tree, sharding):
    if sharding is None:
        return tree
    return jax.tree.map(lambda x: jax.device_put(x, sharding) if eqx.is_array(x) else x, tree)


def solve_batch(
    robot: Robot,
    rotations: ArrayLike,
    translations: ArrayLike | None = None,
    *,
    integrator: FixedSteps = FixedSteps(),
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 40,
    branch: str = "stable",
    chunk_size: int = 16384,
    lanes: int | None = None,
    devices=None,
    progress: bool = False,
    progress_label: str = "solve_batch",
) -> BatchSolution:
    r"""Solve many actuations of one robot; the fast path for workspaces and benchmarks.

    Gives the equilibria of `jax.vmap(cj.solve)` (same discretisation, tolerances, rigid
    initial guess, starts and branch choice), many times faster: each compiled chunk keeps
    a fixed number of *lanes* busy, each lane running Newton on one configuration, its
    starts in order, and taking the next configuration when it is done, all in a
    structure-of-arrays layout. See the module docstring and `benchmarks/README.md`.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `rotations`: `(batch, n)` base rotations, rad. `translations`: `(batch, n)`, m, or
      `None` for all zero (or one `(n,)` row for every element).
    - `integrator`: a [`FixedSteps`][] (the default chooses its steps from the robot as
      in [`solve`][]).
    - `rtol`, `atol`, `max_steps`, `branch`: as in [`solve`][] (`max_steps` Newton steps
      per start).
    - `chunk_size`: configurations per compiled call (memory stays bounded by it; the
      last chunk is padded, so one compilation serves every batch size).
    - `lanes`: configurations in flight at once per device (default on a CPU: a 32nd of
      the slice, between 16 and 128; the whole slice on an accelerator). More lanes mean
      longer vectors; fewer mean less work wasted while the chunk's last configurations
      finish.
    - `devices`: devices to split each chunk over (`jax.shard_map` on a 1-D mesh: each
      device runs its own lanes on its slice); default all local devices of the default
      backend. `chunk_size` is rounded up to a multiple of their number.
    - `progress`: show a progress bar (tqdm, in solves, updated once per chunk);
      `progress_label` is its description.

    **Returns:** a [`BatchSolution`][] (read `converged` and `result` per element, nothing
    is raised).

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
    if int(max_steps) < 1 or int(chunk_size) < 1 or (lanes is not None and int(lanes) < 1):
        raise ValueError("solve_batch: `max_steps`, `chunk_size` and `lanes` must be >= 1.")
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
    from ._solve import _default_tolerance, retry_shifts

    rtol = _default_tolerance(dtype) if rtol is None else float(rtol)
    atol = _default_tolerance(dtype) if atol is None else float(atol)

    devices = list(jax.local_devices() if devices is None else devices)
    mesh = sharding = None
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(
            np.asarray(devices), ("batch",), axis_types=(jax.sharding.AxisType.Auto,)
        )
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        robot = _place(robot, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    chunk = int(min(chunk_size, max(batch, 1)))
    chunk = -(-chunk // len(devices)) * len(devices)
    per_device = chunk // len(devices)
    if lanes is None:
        # Measured on 2 CPU cores (benchmarks/README.md): past ~128 lanes an iteration costs
        # hardly less per lane, and a slice of fewer than ~32 configurations per lane spends
        # much of its time waiting for its slowest one; a GPU wants them all.
        lanes = min(128, max(16, per_device // 32)) if devices[0].platform == "cpu" else per_device
    lanes = int(min(per_device, lanes))

    shifts = np.zeros((1, n), dtype)
    if branch == "stable":
        shifts = np.concatenate([shifts, retry_shifts(n, dtype)])
    shifts = jnp.asarray(shifts)
    options = (rtol, atol, int(max_steps), lanes)
    from tqdm.auto import tqdm

    pieces = []
    with tqdm(total=batch, unit="solve", disable=not progress, desc=progress_label) as bar:
        for start in range(0, max(batch, 1), chunk):
            count = min(start + chunk, batch) - start
            index = np.minimum(np.arange(start, start + chunk), max(batch - 1, 0))
            a = _place(jnp.asarray(rotations[index]), sharding)
            b = _place(jnp.asarray(translations[index]), sharding)
            real = _place(jnp.asarray(np.arange(chunk) < count), sharding)
            out = _solve_chunk(robot, a, b, real, shifts, integrator, options, mesh)
            pieces.append(jax.tree.map(lambda x, m=count: x[:m], out))
            bar.update(max(count, 0))
    return jax.tree.map(lambda *x: jnp.concatenate(x)[:batch], *pieces)
