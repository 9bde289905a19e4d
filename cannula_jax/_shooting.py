r"""Newton shooting on the boundary values at the constraint point.

**Unknowns** $x$. The base twist rates $\zeta_i = u_{iz}(0) - \tau_i(0) = m_i(0)/(G_iJ_i)$ of
every tube, 1/m; with loads also the bending part of the internal moment at $s = 0$,
$\mu(0) = S\,(x_{n+1}, x_{n+2})$ (N m, in $F(0) = I$, i.e. world axes), scaled by
$S = \sum_i E_iI_i$ so that all unknowns are curvatures in 1/m.

**Transmissions.** Behind $s = 0$ tube $i$ is held straight, so no bending acts on it and
its torsional moment is constant, $m_i(0)$. Its material frame therefore turns by
$u_{iz} = \tau_i(\sigma) + \zeta_i$ over the $-\beta_i$ metres from its base, and

$$\psi_i(0) = \alpha_i - \beta_i\,\zeta_i + \int_0^{-\beta_i} \tau_i(\sigma)\,d\sigma,$$

the last term being the built-in twist of any helical part that lies behind $s = 0$.

**Free-end condition.** Vary the energy $E = \sum_i \int \tfrac12 G_iJ_i(\psi_i' -
\tau_i)^2 + B(\psi)\,ds$ (with $B$ the pointwise-minimised bending energy) by $\delta\psi_i$
vanishing at the base: integrating by parts,

$$\delta E = \sum_i \Big[G_iJ_i(\psi_i' - \tau_i)\,\delta\psi_i\Big]_{s=\ell_i}
+ \int (\dots)\,\delta\psi_i\,ds .$$

The integral gives the Euler--Lagrange equations of `_vector_field`; the boundary term
vanishes for every admissible $\delta\psi_i(\ell_i)$ only if
$m_i(\ell_i) = G_iJ_i(u_{iz}(\ell_i) - \tau_i(\ell_i)) = 0$: a free end carries no torsional
moment. The paper prints $\dot\theta_i(\ell) = 0$ for relative angles, which is the same
condition only when all tubes end together with equal end torsions (e.g. circular
tubes); with helices, $\dot\theta_i(\ell) = \tau_i - \tau_n \ne 0$.

**Tip conditions** $c(y)$, the residual read at the end of the integration (a tube's moment
freezes beyond its tip): $c_i = m_i/(G_iJ_i)$ for $i \ge 2$; without loads also $c_1 =
m_1/(G_1J_1)$; with a tip moment $l$ (world) acting on the innermost tip, with
$b = F(\ell_1)^\top l$ its components in $F$'s axes,
$c_1 = (m_1 - b_z)/(G_1J_1)$ and $(c_{n+1}, c_{n+2}) = (\mu - b_{xy})/S$, i.e.
$m(\ell_1) = l$. As many equations as unknowns. $c$ is linear in the state, so the
same function applied to a tangent gives a column of the Jacobian (and, along $s$, the
focal determinant of `_stability`).

**Newton.** The Jacobian $\partial c(y(\ell))/\partial x$ comes from the variational
equations, the field's own linearisation (`jax.linearize`) applied to the tangents
$\partial y/\partial x_j$: the exact derivative of the discrete integration. `newton_step`
takes one undamped Newton step (that of `optimistix.Newton`) and also returns the focal
determinant's minimum (the stability margin at the iterate) and the energy, so a search
over starts knows both without another pass. Without loads the net torque is a first
integral, so on robots of two or three tubes the step integrates $n - 1$ tangents instead
of $n$ (`torque_free_directions`; the same steps and roots). The derivatives of the root
with respect to the design, the actuation and the loads come from the implicit function
theorem on $c$ (optimistix's implicit adjoint, in `_solve`).
"""

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._custom_types import Array
from ._integrator import AbstractIntegrator, integrate
from ._loads import Loads, hanging_mass
from ._robot import Robot, sections, tip_arc_lengths
from ._vector_field import Field, SectionData, State


def stacked_sections(robot: Robot, translation, loads: Loads | None = None) -> SectionData:
    r"""The sections of `_robot.sections` with each tube's precurvature at their middles,
    stacked along a leading axis (what `integrate` scans over).

    `rate` bounds the curvature on each section, for the per-section step rule: each tube's
    largest $|\kappa_i| + |\tau_i|$ there, plus, with loads, what they can bend the tubes
    present by, $M/W$ with $W = \sum E_iI_i$ and $M = |l| + |f|(\ell_1 - s_k) + |g|\sum_i
    \rho_iA_i(\ell_i - s_k)^2/2$ the largest moment of the loads beyond the section's
    start $s_k$, and the Jacobi fields' wavenumber $\sqrt{N/W}$ under the largest force
    there, $N = |f| + |g|\sum_i\rho_iA_i(\ell_i - s_k)$."""
    cut = sections(robot, translation)
    middle = 0.5 * (cut.lower + cut.upper)
    kappa, tau, rate = [], [], []
    for i, tube in enumerate(robot.tubes):
        prec = tube.precurvature
        k, t = jax.vmap(prec)(middle - translation[i])
        kappa.append(jnp.asarray(k, cut.lower.dtype))
        tau.append(jnp.asarray(t, cut.lower.dtype))
        if prec.is_piecewise_constant:
            rate.append(jnp.abs(kappa[-1]) + jnp.abs(tau[-1]))
        else:
            # A varying shape: the largest of five samples across each section.
            span = (cut.upper - cut.lower)[:, None]
            where = cut.lower[:, None] + jnp.linspace(0.0, 1.0, 5) * span
            ks, ts = jax.vmap(jax.vmap(prec))(where - translation[i])
            rate.append(jnp.max(jnp.abs(ks) + jnp.abs(ts), axis=1).astype(cut.lower.dtype))
    rate = jnp.stack(rate, axis=-1)
    present = cut.present.astype(cut.lower.dtype)
    if loads is not None:
        tips = tip_arc_lengths(robot, translation)
        moment = force = jnp.zeros_like(cut.lower)
        if loads.tip_moment is not None:
            moment = moment + jnp.linalg.norm(loads.tip_moment)
        if loads.tip_force is not None:
            size = jnp.linalg.norm(loads.tip_force)
            force = force + size
            moment = moment + size * (tips[0] - cut.lower)
        if loads.gravity is not None:
            line_mass = jnp.stack([t.line_mass for t in robot.tubes])
            size = jnp.linalg.norm(loads.gravity)
            # The tubes present on a section reach past its start; no other tube does.
            force = force + size * jax.vmap(hanging_mass, (None, None, 0, 0))(
                line_mass, tips, present, cut.lower
            )
            beyond = present * (tips[None, :] - cut.lower[:, None])
            moment = moment + size * 0.5 * jnp.sum(line_mass[None, :] * beyond**2, axis=1)
        stiffness = jnp.sum(present * robot.bending_stiffness[None, :], axis=1)
        stiffness = jnp.where(stiffness > 0, stiffness, 1.0)
        # The curvature the loads can add, and the wavenumber of the Jacobi fields (the
        # Newton tangents) under an axial force, sqrt(|n| / EI), which a column has even
        # where the moment vanishes.
        bend = moment / stiffness + jnp.sqrt(force / stiffness)
        # Only a step count: no derivative (a norm's is NaN at a zero load).
        rate = rate + jax.lax.stop_gradient(bend)[:, None]
    return SectionData(
        lower=cut.lower,
        upper=cut.upper,
        present=present,
        kappa=jnp.stack(kappa, axis=-1),
        tau=jnp.stack(tau, axis=-1),
        rate=rate,
    )


def num_unknowns(robot: Robot, loaded: bool) -> int:
    return robot.num_tubes + (2 if loaded else 0)


def bending_scale(field: Field):
    r"""$S = \sum_i E_iI_i$, N m^2: the scale of the moment unknowns."""
    return jnp.sum(field.EI)


def base_twist(field: Field, rotation, zeta):
    r"""$\psi_i(0) = \alpha_i - \beta_i\zeta_i + \int_0^{-\beta_i}\tau_i$."""
    return rotation - field.translation * zeta + field.twist_behind.astype(zeta.dtype)


def start_state(field: Field, rotation, x, *, kinematics=False, energy=False, turn=False) -> State:
    """The state at $s = 0$ for the unknowns `x` (with `turn`, the zero state whose tangent
    is the frame's rotation vector)."""
    n = field.n
    zeta = x[:n]
    psi0 = base_twist(field, rotation, zeta)
    zero = jnp.zeros_like(zeta[0])
    loaded = field.loaded
    # F(0) = I: the loads' components in F's axes start as their world components.
    loads = field.loads if loaded else Loads()
    return State(
        cos=jnp.cos(psi0),
        sin=jnp.sin(psi0),
        torque=field.GJ * zeta,
        moment=bending_scale(field) * x[n:] if loaded else None,
        force=loads.tip_force,
        gravity=loads.gravity,
        tip_moment=loads.tip_moment,
        frame=jnp.eye(3, dtype=zero.dtype) if kinematics else None,
        turn=jnp.zeros(3, zero.dtype) if turn else None,
        position=jnp.zeros(3, zero.dtype) if kinematics else None,
        twist=psi0 if kinematics else None,
        energy=zero if energy else None,
        work=zero if (energy and loaded) else None,
    )


def conditions(field: Field, y: State):
    """The tip conditions $c(y)$ (linear in `y`; zero at an equilibrium)."""
    out = y.torque / field.GJ
    if field.loaded:
        scale = bending_scale(field)
        moment = y.moment
        if y.tip_moment is not None:
            b = y.tip_moment  # F(l_1)^T l
            # Joined, not a scatter (see `torque_free_directions`).
            out = jnp.concatenate([out[:1] - b[2] / field.GJ[0], out[1:]])
            moment = moment - b[:2]
        out = jnp.concatenate([out, moment / scale])
    return out


def _shooting_part(y: State, kinematic: bool = False) -> State:
    """The part of the state the tip conditions depend on (what tangents are needed of),
    and `turn` if carried; with `kinematic`, also the frame and position (for derivatives
    of the tip)."""
    return State(
        cos=y.cos,
        sin=y.sin,
        torque=y.torque,
        moment=y.moment,
        force=y.force,
        gravity=y.gravity,
        tip_moment=y.tip_moment,
        frame=y.frame if kinematic else None,
        turn=y.turn,
        position=y.position if kinematic else None,
    )


def _join(part: State, full: State) -> State:
    """`full` with the parts that `part` has replaced by `part`'s."""
    pick = lambda a, b: b if a is None else a  # noqa: E731
    return State(
        cos=part.cos,
        sin=part.sin,
        torque=part.torque,
        moment=part.moment,
        force=part.force,
        gravity=part.gravity,
        tip_moment=part.tip_moment,
        frame=pick(part.frame, full.frame),
        turn=part.turn,
        position=pick(part.position, full.position),
        twist=full.twist,
        energy=full.energy,
        work=full.work,
    )


class Shot(NamedTuple):
    """What `shoot` returns: the state at the innermost tip, the `(k, k)` Jacobian of the
    tip conditions, the focal determinant's minimum along $s$, the saved states and the
    tangents at the tip (each `None` unless asked for)."""

    end: State
    jacobian: Array | None = None
    margin: Array | None = None
    saved: State | None = None
    tangents: State | None = None


def _rows(a):
    """A small matrix as nested lists of scalars (for the unrolled algebra below)."""
    return [[a[i, j] for j in range(a.shape[1])] for i in range(a.shape[0])]


# --- small dense linear algebra on lists of scalars ------------------------------------


def det(a):
    """Determinant of a small matrix given as nested lists of scalars, by Laplace expansion
    with shared minors (the minors of the last rows are reused by every row above): about
    100 products for 5 x 5, all fused, where a LAPACK call per saved point would cost more
    than the integration step it checks."""
    n = len(a)
    # minors[cols] = det of rows (n - len(cols))..n-1 restricted to the columns `cols`.
    minors = {(j,): a[n - 1][j] for j in range(n)}
    for size in range(2, n + 1):
        row = n - size
        new = {}
        for cols in itertools.combinations(range(n), size):
            terms = []
            for position, j in enumerate(cols):
                rest = cols[:position] + cols[position + 1 :]
                term = a[row][j] * minors[rest]
                terms.append(term if position % 2 == 0 else -term)
            new[cols] = sum(terms[1:], terms[0])
        minors = new
    return minors[tuple(range(n))]


def eliminate(a, rhs):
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
    determinant = sign
    for k in range(n):
        determinant = determinant * a[k][k]
    if rhs is None:
        return None, determinant
    x = [None] * n
    for k in reversed(range(n)):
        acc = rhs[k] - sum(a[k][j] * x[j] for j in range(k + 1, n))
        x[k] = acc / a[k][k]
    return x, determinant


# --- one pass of the backbone ----------------------------------------------------------


def shoot(
    field: Field,
    rotation,
    x,
    secs: SectionData,
    integrator: AbstractIntegrator,
    substeps,
    *,
    tangents: bool = False,
    kinematics: bool = False,
    kinematic_tangents: bool = False,
    energy: bool = False,
    save: bool = False,
    form: bool = True,
    reduced: bool = False,
    stack_last: bool = False,
    active=None,
    differentiable: bool = True,
    factor=None,
) -> Shot:
    r"""Integrate the backbone from the unknowns `x`.

    With `tangents`, also the variational equations for $\partial y/\partial x_j$ (the
    tip conditions' Jacobian) and the focal determinant's minimum along $s$ (`margin`,
    1 at $s = 0$; see `_stability`); with `kinematic_tangents` the tangents include the
    frame and position (so `Shot.tangents.position` is $\partial p(\ell)/\partial x$).

    With `reduced` (Newton's passes; unloaded robots of two or three tubes) the tangents
    are taken along the $n - 1$ [`torque_free_directions`][] only: the margin is the same
    focal determinant, `Shot.jacobian` is [`completed_jacobian`][]'s $\hat J$,
    `Shot.tangents` holds the $n - 1$ tangents, and the boundary form is that of those
    directions (a negative eigenvalue there gives a negative direction of the whole form).

    `factor`: a traced factor on the steps per section (see `integrate`); passes without
    tangents only.
    """
    loaded = field.loaded
    kinematic_tangents = kinematic_tangents and kinematics
    k = x.shape[0]
    # The boundary form under loads needs the frame's tangents: as `turn` unless the
    # frame's own tangents are carried anyway.
    turn = tangents and form and loaded and not kinematic_tangents

    def start(x):
        return start_state(field, rotation, x, kinematics=kinematics, energy=energy, turn=turn)

    if not tangents:
        y1, ys, _ = integrate(
            integrator,
            field,
            start(x),
            secs,
            substeps=substeps,
            save=save,
            active=active,
            differentiable=differentiable,
            factor=factor,
        )
        return Shot(end=y1, saved=ys)
    if factor is not None:
        raise NotImplementedError("shoot: `factor` is for passes without tangents.")

    part = lambda y: _shooting_part(y, kinematic_tangents)  # noqa: E731
    y0, start_linear = jax.linearize(start, x)
    # Without loads, n - 1 torque-free directions give the whole Jacobian and the focal
    # determinant (see `torque_free_directions`); measured per Newton step of 128 lanes on
    # one core (AVX-512, jax 0.10.2): two tubes 4.7 -> 3.0 us, three (paper / staggered)
    # 10.6 -> 8.2 / 19.6 -> 15.0 us, but four 21.5 -> 25.6 us (the best layout of each), so
    # it is used up to three tubes.
    reduce = reduced and not loaded and not kinematic_tangents and 2 <= k <= MOST_REDUCED_TUBES
    directions = torque_free_directions(field) if reduce else jnp.eye(k, dtype=x.dtype)
    # The tangents stacked along one axis, so that the linearised field is applied to all
    # of them at once (as jax.jacfwd does), the primal once. With `stack_last` (the lanes
    # of `solve_batch`) the axis is last unless the pass is reduced: under `vmap` over
    # lanes XLA:CPU runs `(lanes, k, n)` tangents faster with one or two directions and
    # `(lanes, n, k)` with more (four tubes 25.5 -> 21.5 us per Newton step; the loaded
    # batch 1.00x / 1.03x / 1.12x, paper / staggered / helical). A single solve runs as
    # fast either way and compiles 0.1-1.7 s sooner with the axis first (four tubes).
    axis = -1 if stack_last and not reduce else 0
    T0 = jax.vmap(lambda u: part(start_linear(u)), out_axes=axis)(directions)

    def variational(s, yT, section):
        y, T = yT
        dy, linear = jax.linearize(lambda q: field(s, _join(q, y), section), part(y))
        # Only the chosen part of each tangent's derivative is kept: XLA drops the rest.
        return dy, jax.vmap(lambda t: part(linear(t)), in_axes=axis, out_axes=axis)(T)

    def transposed(T):
        """`(directions, conditions)`: row j is the tip conditions of tangent j."""
        return jax.vmap(lambda t: conditions(field, t), in_axes=axis)(T)

    def observe(yT, margin):
        # det J = det J^T, read from the rows as they come (no transpose in the loop);
        # reduced, the conditions of the first n - 1 tubes.
        rows = transposed(yT[1])
        return jnp.minimum(margin, det(_rows(rows[:, :-1] if reduce else rows)))

    (y1, T1), ys, margin = integrate(
        integrator,
        variational,
        (y0, T0),
        secs,
        substeps=substeps,
        save=save,
        saved=lambda yT: yT[0],  # the backbone, not its tangents
        observe=observe,
        acc0=jnp.ones((), x.dtype),
        active=active,
        differentiable=differentiable,
    )
    jacobian = transposed(T1).T  # rows: conditions; reduced, (n, n - 1)
    T1 = jax.tree.map(lambda v: jnp.moveaxis(v, axis, 0), T1)
    # The focal determinant keeps its sign through an even number of focal points at
    # once (a round column buckles in two planes together); the boundary form sees them.
    # A world-fixed tip moment is not conservative in three dimensions (no potential whose
    # Hessian that would be), so the form is read only without one. With loads it needs
    # the frame's tangents, which the search's Newton passes leave out (`form=False`): there
    # the determinant alone decides, and the pass at the root reads the form.
    if form:
        form = boundary_form_pivot(field, y1, T1, jacobian)
        override = (margin > 0) & (form < -_FORM_TOLERANCE)
        if loaded and field.loads.tip_moment is not None:
            override = override & jnp.all(field.loads.tip_moment == 0)
        margin = jnp.where(override, form, margin)
    if reduce:
        jacobian = completed_jacobian(field, jacobian)
    return Shot(
        end=y1,
        jacobian=jacobian,
        margin=margin,
        saved=ys,
        tangents=T1,
    )


#: The most tubes for which the Newton pass integrates n - 1 tangents instead of n.
MOST_REDUCED_TUBES = 3


def torque_free_directions(field: Field):
    r"""`(n - 1, n)`: the directions $v_j = e_j - (G_jJ_j/G_nJ_n)\,e_n$, $j < n$, of the
    unknowns $\zeta$ that keep the net base torque $\sigma = \sum_i G_iJ_i\zeta_i$.

    **Why they suffice without loads.** The bending moment is invariant under a common
    rotation of the tubes, so $\sum_i w_iu_{iy} = -M_x\sum_i w_i\sin\psi_i + M_y\sum_i
    w_i\cos\psi_i = 0$ and the torsion equations conserve $\sum_i m_i$ (a linear first
    integral, which every Runge--Kutta scheme conserves exactly). With $r = m/GJ$ the tip
    conditions, $\sum_i G_iJ_i\,r_i(s) = \sigma$ at every $s$, so $GJ^\top J(s) =
    GJ^\top$ for the Jacobian $J(s) = \partial r(s)/\partial\zeta$. In the basis $P =
    [v_1, \dots, v_{n-1}, e_n]$ (unit determinant) the row combination $GJ^\top/G_nJ_n$
    turns $JP$ block-triangular, and

    $$\det J(s) = \det\big[(JV)_{i<n}\big],$$

    the focal determinant of `_stability` from the first $n - 1$ conditions along the
    $n - 1$ directions alone. Newton's step follows from the same rows (see
    [`completed_jacobian`][])."""
    GJ = field.GJ
    n = GJ.shape[0]
    # Joined, not a scatter into the identity: a scatter cannot be part of one kernel
    # (`_compile.one_kernel`), and the Newton steps of `solve` are one.
    return jnp.concatenate([jnp.eye(n - 1, n - 1, dtype=GJ.dtype), (-GJ[:-1] / GJ[-1])[:, None]], 1)


def completed_jacobian(field: Field, reduced):
    r"""An `(n, n)` stand-in $\hat J$ for the Jacobian, from $JV$ (`reduced`, `(n, n - 1)`,
    the tip conditions along [`torque_free_directions`][]): $\hat J = [JV \mid e_n]\,P^{-1}$,
    i.e. $J$ on the torque-free directions and $e_n$ in place of $Je_n$.

    It keeps what the shooting reads of $J$: $\det\hat J = \det J$, and $GJ^\top\hat J =
    GJ^\top$, so the Newton step $\hat J^{-1}r$ first sets the net torque to zero exactly
    (the conditions are linear in it) and then takes Newton's step within the plane
    $\sigma = 0$, where every root lies; from an iterate on that plane (the lumped starts
    are on it, $\sum_i\partial E_b/\partial\phi_i = 0$) it is Newton's step itself. The
    unrolled eliminations of the chord steps and the error estimate take it as they would
    take $J$."""
    GJ = field.GJ
    n = GJ.shape[0]
    # P^{-1} = I - e_n w^T with w = (-GJ_j / GJ_n, 0): only the last row changes.
    last = jnp.concatenate([reduced[-1] + GJ[:-1] / GJ[-1], jnp.ones((1,), reduced.dtype)])
    upper = jnp.concatenate([reduced[:-1], jnp.zeros((n - 1, 1), reduced.dtype)], axis=1)
    return jnp.concatenate([upper, last[None]], axis=0)


#: How negative the normalised boundary form's smallest pivot must be to override the
#: focal determinant (round-off on a stable root is far smaller).
_FORM_TOLERANCE = 1e-6


def boundary_form(field: Field, y: State, T: State, jacobian):
    r"""The second variation on the family of shooting solutions at a root, `(k, k)`.

    Along that family the potential energy's first variation is a boundary term at the
    tip $\ell_1$, the tip conditions paired with the configuration they act on:
    $\delta\Pi = \sum_r g_r\,w_r\,c_r$, with $w = (G_iJ_i, S, S)$ undoing the conditions'
    scaling, $g_i = \delta\psi_i + \theta_z$ the rotation of tube $i$ about the tangent
    (its twist relative to $F$, frozen past its own tip, plus $F$'s turn), and
    $g_{n+1,n+2} = \theta_{xy}$ the bending rotation, where $F^\top\delta F = \hat\theta$ at
    $\ell_1$ (a tube that has ended still carries its frozen torque to $\ell_1$ in the
    family, so its pairing is read there too). At a root ($c = 0$) the Hessian is
    therefore $H = G^\top W J$, $G = \partial g/\partial x$, $J = \partial c/\partial x$:
    matched to the autodiff Hessian of $\Pi$ to 1e-8 on the staggered test robot under
    loads. A stable equilibrium is a minimum on that family too, so $H$ is positive
    semi-definite there; returned symmetrised. Without loads there is no frame and
    $g_i = \delta\psi_i$.
    """
    c, sn = y.cos[None, :], y.sin[None, :]
    twist = (c * T.sin - sn * T.cos) / (c**2 + sn**2)  # (k, n): d psi_i / d x_j
    rows = [twist.T]
    weights = [field.GJ]
    if field.loaded:
        if T.turn is not None:
            theta = T.turn  # (k, 3)
        else:
            # hat(theta) = F^T dF, (k, 3, 3), by sums of products, not a matrix product:
            # see below.
            body = jnp.sum(y.frame[None, :, :, None] * T.frame[:, :, None, :], axis=1)
            theta = jnp.stack([body[:, 2, 1], body[:, 0, 2], body[:, 1, 0]], axis=1)
        rows = [(twist + theta[:, 2][:, None]).T, theta[:, :2].T]
        weights.append(jnp.broadcast_to(bending_scale(field), (2,)))
    G = jnp.concatenate(rows)
    W = jnp.concatenate(weights)
    # G^T W J as a sum of products: a matrix product could not be part of the one kernel
    # of `solve`'s Newton steps (`_compile.one_kernel`), where four tubes compute this.
    H = jnp.sum(G[:, :, None] * (W[:, None] * jacobian)[:, None, :], axis=0)
    return 0.5 * (H + H.T)


def smallest_pivot(a, rhs=None):
    """The smallest pivot of $LDL^\top$ without pivoting of a small symmetric matrix
    given as nested lists (of scalars, or of arrays of one shape: elementwise): positive
    iff the matrix is positive definite (the pivots are the ratios of its leading minors).

    With `rhs` (a list), also the solution of $a x = $ `rhs` by the same elimination:
    `(smallest, x)`, meaningful where the matrix is positive definite (where no pivoting
    is needed): one elimination instead of this one and [`eliminate`][]'s pivoted one."""
    a = [list(row) for row in a]
    b = None if rhs is None else list(rhs)
    k = len(a)
    smallest = a[0][0]
    safe = []
    for j in range(k):
        pivot = a[j][j]
        smallest = jnp.minimum(smallest, pivot)
        safe.append(jnp.where(jnp.abs(pivot) > 1e-300, pivot, 1e-300))
        for i in range(j + 1, k):
            factor = a[i][j] / safe[j]
            a[i] = [a[i][m] - factor * a[j][m] for m in range(k)]
            if b is not None:
                b[i] = b[i] - factor * b[j]
    if b is None:
        return smallest
    x = [None] * k
    for j in reversed(range(k)):
        x[j] = (b[j] - sum(a[j][m] * x[m] for m in range(j + 1, k))) / safe[j]
    return smallest, x


def boundary_form_pivot(field: Field, y: State, T: State, jacobian):
    """The smallest pivot of the boundary form scaled to a unit diagonal: in $(0, 1]$
    iff it is positive definite, clipped to $[-1, 1]$."""
    H = boundary_form(field, y, T, jacobian)
    d = jnp.abs(jnp.diagonal(H))
    floor = jnp.maximum(jnp.max(d), jnp.finfo(H.dtype).tiny) * 1e-12
    scale = jax.lax.rsqrt(jnp.maximum(d, floor))
    return jnp.clip(smallest_pivot(_rows(H * scale[:, None] * scale[None, :])), -1.0, 1.0)


def total_energy(field: Field, x, end: State):
    """Elastic energy (with the transmissions' torsion) and the work of the forces, J."""
    zeta = x[: field.n]
    transmission = jnp.sum(0.5 * field.GJ * zeta**2 * (-field.translation))
    work = end.work if end.work is not None else jnp.zeros_like(end.energy)
    return end.energy + transmission, work


def newton_delta(jacobian, r):
    """The step $J^{-1} r$ (unrolled elimination)."""
    return jnp.stack(eliminate(_rows(jacobian), [r[i] for i in range(r.shape[0])])[0])


def chord_step(field, rotation, x, secs, integrator, substeps, jacobian, active=None):
    """One chord step from `x`: Newton's step with a Jacobian given (of an earlier
    iterate), so that the pass integrates the backbone alone, no tangents. Returns
    `(new, finite, delta)`."""
    shot = shoot(
        field, rotation, x, secs, integrator, substeps, active=active, differentiable=False
    )
    delta = newton_delta(jacobian, conditions(field, shot.end))
    new = x - delta
    return new, jnp.all(jnp.isfinite(new)), delta


def newton_step(
    field,
    rotation,
    x,
    secs,
    integrator,
    substeps,
    rtol,
    atol,
    active=None,
    *,
    energy=True,
    stack_last=False,
):
    """One undamped Newton step from `x`, without derivatives through it.

    Returns `(new, small, finite, margin, potential, delta, jacobian)`: the next iterate,
    whether the step was below the tolerance, whether everything stayed finite, the
    stability margin and potential energy (elastic minus the work of the forces) at `x`,
    the step, and the tip conditions' Jacobian at `x` ([`completed_jacobian`][]'s stand-in
    where the pass is reduced, see `shoot`). Without `energy`, the potential is `None` and
    the margin is the focal determinant's alone (no boundary form).
    `stack_last`: the tangents' layout for many lanes under `vmap` (see `shoot`).
    """
    shot = shoot(
        field,
        rotation,
        x,
        secs,
        integrator,
        substeps,
        tangents=True,
        energy=energy,
        # Without loads the boundary form costs nothing extra; with them it would need
        # the frame's tangents on every step of the search (see `shoot`).
        form=energy and not field.loaded,
        reduced=True,
        stack_last=stack_last,
        active=active,
        differentiable=False,
    )
    end, jac, margin = shot.end, shot.jacobian, shot.margin
    delta = newton_delta(jac, conditions(field, end))
    new = x - delta
    finite = jnp.all(jnp.isfinite(new))
    small = jnp.all(jnp.abs(delta) < atol + rtol * jnp.abs(new))
    if not energy:
        return new, small, finite, margin, None, delta, jac
    elastic, work = total_energy(field, x, end)
    return new, small, finite, margin, elastic - work, delta, jac
