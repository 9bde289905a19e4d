r"""Starting points for Newton: the torsionally rigid guess and a lumped torsion model.

**Rigid guess.** Torsionally rigid tubes ($GJ \to \infty$) keep $\psi_i(s) = \phi_i +
\Phi_i(s)$, $\Phi_i = \int_0^s\tau_i$, with $\phi_i = \psi_i(0)$. The bending energy of that
shape (the pointwise-minimised $B = \tfrac12\sum_iE_iI_i\kappa_i^2 -
\tfrac1{2W}|\sum_i w_ie^{\mathrm i\psi_i}|^2$ of `_vector_field`) is

$$E_b(\phi) = \text{const} - \tfrac12\sum_{ij}\big[P_{ij}\cos(\phi_i - \phi_j)
- Q_{ij}\sin(\phi_i-\phi_j)\big],\qquad
P_{ij} + \mathrm iQ_{ij} = \int \frac{w_iw_j}{W}e^{\mathrm i(\Phi_i - \Phi_j)}\,ds,$$

so one integration gives it for every $\phi$. Integrating $m_i' = -w_iu_{iy}$ along the
rigid shape with free ends gives the first-order base twist rates
$\zeta_i^{(0)}(\phi) = \frac{1}{G_iJ_i}\int w_iu_{iy}\,ds = -\frac{1}{G_iJ_i}
\frac{\partial E_b}{\partial\phi_i}$, exact to first order in $1/GJ$.

**Lumped torsion model.** Long transmissions wind up: the base angle $\phi_i$ is not the
actuator's $\phi_i^0 = \alpha_i + \int_0^{-\beta_i}\tau_i$. Treating each tube as a torsion
spring of length $\ell_i = -\beta_i + \tfrac12\ell_i^+$ (the transmission plus half the
part beyond $s = 0$, over which the bending torque is spread) gives the energy of $n$
angles

$$E_L(\phi) = \sum_i \frac{G_iJ_i}{2\ell_i}(\phi_i - \phi_i^0)^2 + E_b(\phi).$$

For two equal, fully overlapping tubes it has several minima iff
$\lambda L(L_t + L/2) > 1$, always before the exact threshold
$\sqrt\lambda L_t\tan\sqrt\lambda L = 1$ (Gilbert et al. 2016; at $L_t = 0$:
$\sqrt\lambda L = \sqrt2$ against $\pi/2$, and $\lambda L L_t \to 1$ from below as
$L_t/L \to \infty$), which is the side to err on. (The whole curved length, the earlier
choice, saw several minima on 78 % of the paper robot's rotations, where 4 % have two
stable equilibria; half of it sees 17 %, and on 2 000 random actuations of each benchmark
robot the default is still the lowest-energy stable equilibrium every time:
`benchmarks/branch_policy.py`.) Its local minima are the starts of [`solve`][]'s branch
choice, lowest $E_L$ first: the rigid guesses $\zeta^{(0)}(\phi^*)$ at each minimum
$\phi^*$. They are found by Newton from the discrete local minima of $E_L$ on a grid of
relative angles (12 per angle for three tubes), each grid point at the common rotation that
minimises the springs' energy exactly ($E_b$ depends on relative angles only); this finds
the same lowest minimum as Newton from every point of a finer grid, at an eighth of the
cost. Where $E_L$ has one minimum (most
configurations) one Newton solve suffices.

**Coarse polish** ([`solve_batch`][] only). There the first start (the lowest minimum's)
is then moved by a few steps of Newton's method on the shooting problem itself on a coarse
discretisation, two Tsit5 steps per section (`coarse_polish`): without loads one Newton
step and three chord steps (its Jacobian kept, the backbone integrated without tangents),
with loads two of each. It is kept only where those steps stayed finite and the last one
was below 1e-2 relative, else the rigid guess is. On *strongly coupled* robots (two tubes
that each bend by more than `STRONG_COUPLING` rad over one section, see
[`coupling_angle`][]) two coarse steps per section leave the root up to a few 1e-3 from the
fine one; there a block's polish takes two coarse Newton steps and then one chord step on
the fine discretisation.
The coarse root lies within about 1e-4 (paper robot) to 1e-6 (staggered, helical robots)
of the fine one, so Newton on the fine discretisation then needs one or two steps instead
of about four, while a coarse chord step over many lanes costs a fraction of a fine Newton
step.
Measured on 10 000 random actuations of each benchmark robot: the fine Newton steps per
configuration fall from 6.9 / 4.0 / 3.2 to 5.7 / 1.7 / 1.1 (paper / staggered / helical),
and every equilibrium is the one found without the polish (tips within 6e-14 m; and the
branch choice still returns the lowest-energy stable equilibrium on 2 000 actuations of
each robot of `benchmarks/branch_policy.py`). A single [`solve`][] does not polish: on one
lane a coarse step costs nearly as much as a fine one (XLA's per-kernel work dominates),
and its compilation took about 2 s longer.
"""

import dataclasses
import functools
import itertools
import operator

import jax
import jax.numpy as jnp
import numpy as np

from ._compile import computed_once, one_kernel
from ._custom_types import Array, Float
from ._integrator import FixedSteps, integrate, piecewise_angle
from ._loads import combined_force
from ._shooting import base_twist, chord_step, newton_step, smallest_pivot
from ._vector_field import State, unit_pair

#: The share of a tube's length beyond s = 0 that its lumped torsion spring counts.
CURVED_SHARE = 0.5


def coefficients(field, secs, integrator, substeps, active=None):
    r"""$P$, $Q$ (`(n, n)`) of the rigid bending energy.

    Where every tube's precurvature is piecewise constant, each section has constant
    $w_i$, $W$ and rates $r_i = \tau_i$ (0 for a tube not present), so $\Phi_i$ is
    linear there and the integral is closed-form: on a section of length $L$ starting at
    $\Phi$,
    $$\int_0^L e^{\mathrm i(\Phi_i - \Phi_j + d_{ij}t)}\,dt
    = L\,e^{\mathrm i(\Phi_i - \Phi_j + d_{ij}L/2)}\,\mathrm{sinc}(d_{ij}L/2),
    \qquad d_{ij} = r_i - r_j.$$
    Otherwise the integrands are integrated along the rigid shape."""
    if all(t.precurvature.is_piecewise_constant for t in field.robot.tubes):
        return _closed_form_coefficients(field, secs)

    def f(s, y, section):
        rigid, _ = y
        d_rigid = field(s, rigid, section, rigid=True)
        kappa, _ = field.precurvature(s, section)
        w, total = field.weights(kappa, section)
        c, sn = unit_pair(rigid.cos, rigid.sin)
        scale = w[:, None] * w[None, :] / total
        dP = scale * (c[:, None] * c[None, :] + sn[:, None] * sn[None, :])
        dQ = scale * (sn[:, None] * c[None, :] - c[:, None] * sn[None, :])
        return d_rigid, (dP, dQ)

    n = field.n
    dtype = secs.lower.dtype
    rigid0 = State(cos=jnp.ones(n, dtype), sin=jnp.zeros(n, dtype), torque=jnp.zeros(n, dtype))
    zeros = jnp.zeros((n, n), dtype)
    (_, (P, Q)), _, _ = integrate(
        integrator,
        f,
        (rigid0, (zeros, zeros)),
        secs,
        substeps=substeps,
        active=active,
        differentiable=False,
    )
    return P, Q


def _closed_form_coefficients(field, secs):
    length = secs.upper - secs.lower  # (sections,)
    w, total = jax.vmap(lambda sec: field.weights(sec.kappa, sec))(
        secs
    )  # (sections, n), (sections,)
    rate = secs.present * secs.tau
    turn = rate * length[:, None]
    start = jnp.cumsum(turn, axis=0) - turn  # Phi_i at each section's start
    angle = start[:, :, None] - start[:, None, :] + 0.5 * (turn[:, :, None] - turn[:, None, :])
    half = 0.5 * (rate[:, :, None] - rate[:, None, :]) * length[:, None, None]
    # sinc(x) = sin(x)/x without the 0/0 (the second-order series below 1e-4).
    small = jnp.abs(half) < 1e-4
    safe = jnp.where(small, 1.0, half)
    sinc = jnp.where(small, 1.0 - half**2 / 6.0, jnp.sin(safe) / safe)
    scale = w[:, :, None] * w[:, None, :] / total[:, None, None] * length[:, None, None] * sinc
    return jnp.sum(scale * jnp.cos(angle), axis=0), jnp.sum(scale * jnp.sin(angle), axis=0)


def _over(coefficient, ndim: int):
    """A per-tube `(n,)` or per-pair `(n, n)` coefficient of one configuration with unit
    trailing axes up to `ndim` axes, so that it broadcasts over the starts; one given per
    start (with the starts' trailing axes already) is returned as it is."""
    return coefficient.reshape(coefficient.shape + (1,) * (ndim - coefficient.ndim))


def _pair_terms(P, Q, c, sn):
    r"""$(a_{ij}, b_{ij}) = (P_{ij}\cos\Delta_{ij} - Q_{ij}\sin\Delta_{ij},\;
    P_{ij}\sin\Delta_{ij} + Q_{ij}\cos\Delta_{ij})$ with $\Delta_{ij} = \phi_i - \phi_j$,
    from the `(n, ...)` cosines `c` and sines `sn` of the angles: `(n, n, ...)` arrays."""
    cos = c[:, None] * c[None, :] + sn[:, None] * sn[None, :]
    sin = sn[:, None] * c[None, :] - c[:, None] * sn[None, :]
    return P * cos - Q * sin, P * sin + Q * cos


def bending_terms(P, Q, phi, stored: bool = False):
    r"""$\nabla E_b$, $\nabla^2E_b$ and $E_b$ (up to its constant) at the angles `phi`,
    `(n, ...)` (any trailing axes: many points at once, elementwise on contiguous vectors):
    `(n, ...)`, `(n, n, ...)` and `(...)` arrays, where

    $$\frac{\partial E_b}{\partial\phi_i} = \sum_j P_{ij}\sin(\phi_i - \phi_j) +
    Q_{ij}\cos(\phi_i - \phi_j),\qquad \frac{\partial^2 E_b}{\partial\phi_i\partial\phi_k}
    = \delta_{ik}\sum_{j\ne i}A_{ij} - (1 - \delta_{ik})A_{ik},$$

    with $A_{ij} = P_{ij}\cos(\phi_i-\phi_j) - Q_{ij}\sin(\phi_i - \phi_j)$. `P`, `Q`:
    `(n, n)`, or `(n, n, ...)` with the angles' trailing axes (one configuration per start).

    Written over `(n, n, ...)` arrays, not entry by entry: the $n^2$ entries as arrays of
    their own were a tenth of the four-tube robot's traced `solve` (and its compile). With
    `stored`, the cosines and sines are stored once (`computed_once`): every entry that
    reads them is fused on its own and would otherwise compute them again."""
    n, lead = phi.shape[0], phi.ndim - 1
    P, Q = _over(P, 2 + lead), _over(Q, 2 + lead)
    if stored:
        c, sn = computed_once(lambda p: (jnp.cos(p), jnp.sin(p)), phi)
    else:
        c, sn = jnp.cos(phi), jnp.sin(phi)
    a, b = _pair_terms(P, Q, c, sn)
    eye = _over(jnp.eye(n, dtype=phi.dtype), 2 + lead)
    A = a * (1.0 - eye)
    # Sums over j as additions of slices, not reductions: they fuse with the terms (a
    # reduction over the middle axis of a batch's (n, n, starts) is a slower kernel of its
    # own on XLA:CPU).
    gradient = _add_along(b, 1)
    row = _add_along(A, 1)
    hessian = eye * row[:, None] - A
    energy = -0.5 * _add_along(row, 0)
    return gradient, hessian, energy


def _add_along(x, axis: int):
    """`jnp.sum(x, axis)` for a short axis, as additions of its slices (they fuse with the
    terms; see [`bending_terms`][])."""
    index = (slice(None),) * axis
    return functools.reduce(operator.add, [x[index + (j,)] for j in range(x.shape[axis])])


def grid_bending_energy(P, Q, phi0, relative: np.ndarray):
    r"""$E_b(\phi^0 + d)$ (up to its constant, as in [`bending_terms`][]) at every row $d$ of
    the constant `(points, n)` grid `relative` (any common rotation of a row changes nothing:
    $E_b$ depends on the differences only).

    With $\Delta_{ij} = \phi^0_i - \phi^0_j$ and the grid's $r_{ij} = d_i - d_j$,
    $$P_{ij}\cos(\Delta_{ij} + r_{ij}) - Q_{ij}\sin(\Delta_{ij} + r_{ij})
    = a_{ij}\cos r_{ij} - b_{ij}\sin r_{ij},$$
    $a_{ij} = P_{ij}\cos\Delta_{ij} - Q_{ij}\sin\Delta_{ij}$,
    $b_{ij} = P_{ij}\sin\Delta_{ij} + Q_{ij}\cos\Delta_{ij}$: $n$ cosines and sines per
    configuration and a product with constant tables, where evaluating $E_b$ point by point
    takes $2n$ transcendental functions per point (up to 30 % of the start table's time,
    measured on four tubes). $P$ is symmetric and $Q$ antisymmetric (`coefficients`), so
    the terms of $(i, j)$ and $(j, i)$ are equal, and the sum runs over $i < j$ only,
    $E_b = -\sum_{i<j}(a_{ij}\cos r_{ij} - b_{ij}\sin r_{ij})$: half the products."""
    n = phi0.shape[0]
    if n < 2:
        return jnp.zeros(relative.shape[0], phi0.dtype)
    upper = [(i, j) for i in range(n) for j in range(i + 1, n)]
    r = np.stack([relative[:, i] - relative[:, j] for i, j in upper], axis=1)
    # a and b over (n, n) arrays, not pair by pair (a tenth as many operations to trace on
    # four tubes), then the upper triangle's entries stacked: XLA:CPU turns the product
    # with a stack of entries into elementwise work, but keeps a slow `dot` for a gather
    # or a concatenation of rows (measured: 4x and 5x slower in a batch).
    a, b = _pair_terms(P, Q, jnp.cos(phi0), jnp.sin(phi0))
    a = jnp.stack([a[i, j] for i, j in upper])
    b = jnp.stack([b[i, j] for i, j in upper])
    dtype = phi0.dtype
    cos_r, sin_r = jnp.asarray(np.cos(r), dtype), jnp.asarray(np.sin(r), dtype)
    return -(cos_r @ a - sin_r @ b)


def rigid_guess(field, P, Q, phi):
    r"""$\zeta^{(0)}(\phi) = -\nabla E_b(\phi) / GJ$ at the `(..., n)` angles `phi` (any
    leading axes: elementwise, not through `vmap`, whose batching of the terms doubled
    their tracing)."""
    gradient, _, _ = bending_terms(P, Q, jnp.moveaxis(phi, -1, 0))
    return -jnp.moveaxis(gradient, 0, -1) / field.GJ.reshape((1,) * (phi.ndim - 1) + (-1,))


def actuator_angles(field, rotation):
    r"""$\phi^0_i = \alpha_i + \int_0^{-\beta_i}\tau_i$: the untwisted base angles."""
    return base_twist(field, rotation, jnp.zeros_like(rotation))


def relative_grid(num_tubes: int, per_tube: int) -> np.ndarray:
    """Offsets of tubes 2..n's angles on a grid over $(-\\pi, \\pi]$ (tube 1 at 0)."""
    angles = np.linspace(-np.pi, np.pi, per_tube, endpoint=False)
    rows = [np.concatenate([[0.0], c]) for c in itertools.product(angles, repeat=num_tubes - 1)]
    return np.asarray(rows).reshape(-1, num_tubes)


def grid_size(num_tubes: int) -> int:
    """Grid points per relative angle of the lumped search."""
    return {1: 1, 2: 32, 3: 12, 4: 8}.get(num_tubes, 5)


def _order_key(values):
    """`values` with NaN and $+\\infty$ taken as the largest finite number, so that an index
    set to $+\\infty$ (taken) sorts after every entry not yet taken."""
    big = jnp.finfo(values.dtype).max
    return jnp.where(jnp.isnan(values) | (values > big), big, values)


def smallest(values, count: int):
    """The indices of the `count` smallest of the 1-D `values`, in the order of a stable
    `jnp.argsort(values)[:count]` (NaN taken as $+\\infty$). By `count` passes of argmin:
    XLA's CPU sort calls a comparator per comparison, which made `argsort` on the grid's
    144 points a third of a batched paper-robot solve."""
    key = _order_key(values)

    # A loop, not `count` unrolled passes: XLA:CPU compiles a small loop as one kernel
    # where `enable_loop_kernels` lets it, and runs each unrolled pass as kernels of its own.
    # Selects, not scatters, so that the loop can be one kernel (`_compile.one_kernel`).
    def take(k, carry):
        key, picked = carry
        index = jnp.argmin(key).astype(jnp.int32)
        taken = jnp.arange(key.shape[0]) == index
        return jnp.where(taken, jnp.inf, key), jnp.where(jnp.arange(count) == k, index, picked)

    picked = jnp.zeros(count, jnp.int32)
    return one_kernel(lambda c: jax.lax.fori_loop(0, count, take, c), (key, picked))[1]


def stable_order(values):
    """`jnp.argsort(values, stable=True)` along the last axis (NaN taken as $+\\infty$) for a
    short axis, by ranks: entry $i$ goes to place $r_i = \\#\\{j : v_j < v_i$ or
    ($v_j = v_i$ and $j < i$)$\\}$. Elementwise work on $m^2$ pairs, where XLA's CPU sort
    calls a comparator per comparison and `m` passes of argmin are `m` reductions."""
    key = _order_key(values)
    m = key.shape[-1]
    # Pairs (i, j) on the last two axes, every operand of the same rank.
    lead = (1,) * (key.ndim - 1)
    i, j = jnp.arange(m).reshape(lead + (m, 1)), jnp.arange(m).reshape(lead + (1, m))
    mine, other = key[..., :, None], key[..., None, :]
    rank = jnp.sum((other < mine) | ((other == mine) & (j < i)), axis=-1)
    # The inverse permutation of the ranks, as a one-hot sum (no scatter): place r holds
    # the i whose rank is r.
    return jnp.sum(jnp.where(rank[..., :, None] == j, i, 0), axis=-2)


#: [`grid_minima`][] gathers up to `CAPACITY * count` minima per row before it falls back to
#: argmin passes: the paper robot's 144-point grid has up to 9 (8 picked), in about half its
#: blocks of 128 configurations.
CAPACITY = 2


def grid_minima(values, count: int):
    r"""The `count` smallest finite entries of `values` (`(..., G)`, $+\infty$ where a grid
    point is not a local minimum) along the last axis, lowest first, ties by index.

    Returns `(pick, real)`: `(..., count)` indices and whether each is a finite entry (the
    picks after the last finite one are fillers, never real).

    Where no row has more than `CAPACITY * count` finite entries (every block of the
    benchmark robots' grids measured, 4 096 actuations each) they are gathered in index
    order by their running count and put in order by [`stable_order`][]; otherwise the
    picks are `count` passes of argmin ([`smallest`][]). The picks that are real are the
    same either way (those of a stable argsort). Measured on 128 rows of 144 points with
    two or three finite entries: 1.3 us per row instead of 4.1. The choice is one
    `lax.cond` for all rows, so pass a whole block of rows at once."""
    key = _order_key(values)
    big = jnp.finfo(key.dtype).max
    finite = key < big
    shape, G = key.shape[:-1], key.shape[-1]
    count = min(count, G)
    slots = min(CAPACITY * count, G)
    rows = finite.reshape(-1, G)

    def few(key):
        # The s-th finite entry of a row goes to slot s; the other slots keep index 0.
        slot = jnp.where(rows, jnp.cumsum(rows, axis=-1) - 1, slots)

        def gather(s):
            return (
                jnp.zeros(slots, jnp.int32).at[s].set(jnp.arange(G, dtype=jnp.int32), mode="drop")
            )

        pick = jax.vmap(gather)(slot)
        real = jnp.arange(slots)[None, :] < jnp.sum(rows, axis=-1, keepdims=True)
        flat = key.reshape(-1, G)
        order = stable_order(jnp.where(real, jnp.take_along_axis(flat, pick, -1), jnp.inf))
        order = order[:, :count]
        pick = jnp.take_along_axis(pick, order, -1)
        return pick.reshape(shape + (count,)), jnp.take_along_axis(real, order, -1).reshape(
            shape + (count,)
        )

    def many(key):
        pick = jax.vmap(lambda row: smallest(row, count))(key.reshape(-1, G))
        return pick.reshape(shape + (count,)), jnp.take_along_axis(rows, pick, -1).reshape(
            shape + (count,)
        )

    return jax.lax.cond(jnp.all(jnp.sum(rows, axis=-1) <= slots), few, many, key)


def _lumped_terms(P, Q, phi0, spring, d):
    r"""Gradient `(n, ...)`, Hessian `(n, n, ...)` and value `(...)` of $E_L$ at the offsets
    `d` (`(n, ...)`) from $\phi^0$. `P`, `Q` (`(n, n)`), `phi0` and `spring` (`(n,)`) are
    those of one configuration, or have the trailing axes of `d` (one entry per start)."""
    lead = d.ndim - 1
    phi0, spring = _over(phi0, 1 + lead), _over(spring, 1 + lead)
    gb, Hb, Eb = bending_terms(P, Q, phi0 + d, stored=True)
    eye = _over(jnp.eye(d.shape[0], dtype=d.dtype), 2 + lead)
    energy = Eb + 0.5 * _add_along(spring * d**2, 0)
    return spring * d + gb, Hb + eye * spring[:, None], energy


def lumped_newton(P, Q, phi0, spring, lipschitz, d, iterations: int = 12):
    r"""`iterations` safeguarded Newton steps on $E_L$ from the offsets `d` (`(n, starts)`:
    each tube's offsets one contiguous vector over the starts, so that the search is
    elementwise work). The coefficients are those of one configuration or per-start
    arrays, as in `_lumped_terms`; `lipschitz` bounds $\nabla^2 E_L$ (the gradient step
    where the Hessian is not positive definite). Steps are clipped to 0.5 rad. Returns the
    `(n, starts)` ends."""
    n = d.shape[0]
    R = range(n)

    def newton(d, _):
        # Stored once: the elimination and the pivots read each entry many times.
        g, H = computed_once(lambda d: _lumped_terms(P, Q, phi0, spring, d)[:2], d)
        g, H = [g[i] for i in R], [[H[i, k] for k in R] for i in R]
        # The step is taken only where the Hessian is positive definite, which the same
        # elimination (without pivoting) tells.
        pivot, step = smallest_pivot(H, g)
        ok = pivot > 0
        for value in step:
            ok = ok & jnp.isfinite(value)
        step = [jnp.where(ok, st, gi / lipschitz) for st, gi in zip(step, g)]
        return d - jnp.clip(jnp.stack(step), -0.5, 0.5), None

    # One kernel where unbatched (`solve`'s start table; see `_compile.one_kernel`).
    return one_kernel(lambda d: jax.lax.scan(newton, d, None, length=iterations)[0], d)


def lumped_grid(field, rotation, P, Q):
    r"""The lumped energy $E_L$ of one configuration on its grid.

    Returns `(phi0, spring, lipschitz, grid, key)`: $\phi^0$, the springs' stiffnesses
    $G_iJ_i/\ell_i$ (`(n,)`), the bound of [`lumped_newton`][], the `(G, n)` offsets from
    $\phi^0$ of the grid's points and `(G,)` $E_L$ at the grid's discrete local minima
    (periodic neighbours), $+\infty$ elsewhere."""
    n = field.n
    phi0 = actuator_angles(field, rotation)
    dtype = phi0.dtype
    length = -field.translation + CURVED_SHARE * jnp.maximum(field.tips, 0.0)
    spring = field.GJ / jnp.maximum(length, 1e-3 * jnp.max(length))
    rho = jnp.sqrt(P**2 + Q**2) * (1.0 - jnp.eye(n, dtype=dtype))
    lipschitz = jnp.max(spring) + 2.0 * jnp.max(jnp.sum(rho, axis=1))
    # The lumped energy on a grid of relative angles (tube 1 at phi^0); Newton runs only
    # from the grid's discrete local minima, lowest first.
    # The bending energy depends on the relative angles only, so each grid point gets the
    # common rotation that minimises the springs' energy exactly.
    per = grid_size(n)
    relative = relative_grid(n, per)
    grid = jnp.asarray(relative, dtype)
    grid = grid - (grid @ spring / jnp.sum(spring))[:, None]
    # Stored once: the neighbour tests and the picks read every point several times. The
    # energies are computed outside the branch, which only stores them: computed inside it
    # under `vmap`, this stage of the start table ran 2.4 -> 3.5 us per actuation (paper
    # robot, one core).
    on_grid = computed_once(
        lambda v: v,
        grid_bending_energy(P, Q, phi0, relative)
        + sum(0.5 * spring[i] * grid[:, i] ** 2 for i in range(n)),
    )
    if n > 1:
        table = on_grid.reshape((per,) * (n - 1))
        lowest = jnp.ones(table.shape, bool)
        for axis in range(n - 1):
            for shift in (1, -1):
                lowest = lowest & (table <= jnp.roll(table, shift, axis=axis))
        lowest = lowest.reshape(-1)
    else:
        lowest = jnp.ones(1, bool)
    return phi0, spring, lipschitz, grid, jnp.where(lowest, on_grid, jnp.inf)


def lumped_setup(field, rotation, P, Q, count: int):
    r"""The lumped search of one configuration up to its Newton steps.

    Returns `(phi0, spring, lipschitz, starts, real)`: as [`lumped_grid`][], then the
    `(2 count, n)` offsets to start Newton from (the grid's discrete local minima, lowest
    first) and `(2 count,)` which of them are such minima (the rows after the last are
    fillers, never minima). For a block of configurations, [`start_tables`][] picks with
    [`grid_minima`][] instead (the same real rows)."""
    phi0, spring, lipschitz, grid, key = lumped_grid(field, rotation, P, Q)
    # Twice as many as wanted: two grid minima may lead to one minimum.
    pick = smallest(key, min(2 * count, grid.shape[0]))
    real = key[pick] < jnp.finfo(key.dtype).max  # not +inf (no minimum) or NaN
    return phi0, spring, lipschitz, grid[pick], real


def lumped_select(P, Q, phi0, spring, real, ends, count: int):
    """The distinct local minima of $E_L$ among Newton's `ends` (`(starts, n)` offsets; a
    row that is not `real` is never one), lowest first: `(phi, valid)` as in
    [`lumped_minima`][]."""
    n = phi0.shape[0]
    g, H, energies = _lumped_terms(P, Q, phi0, spring, ends.T)
    scale = jnp.max(spring)
    settled = jnp.max(jnp.abs(g), axis=0) < 1e-6 * scale
    minimum = real & (smallest_pivot([[H[i, k] for k in range(n)] for i in range(n)]) > 0)
    minimum = minimum & settled
    order = stable_order(jnp.where(minimum, energies, jnp.inf))
    ends, minimum = ends[order], minimum[order]
    # A minimum is new unless an earlier (lower) one lies within 0.05 rad of it.
    distance = jnp.max(jnp.abs(ends[:, None, :] - ends[None, :, :]), axis=-1)
    earlier = jnp.tril(jnp.ones((ends.shape[0],) * 2, bool), k=-1)
    duplicate = jnp.any(earlier & minimum[None, :] & (distance < 0.05), axis=1)
    new = minimum & ~duplicate
    index = jnp.nonzero(new, size=count, fill_value=0)[0]
    found = jnp.sum(new)
    valid = jnp.arange(count) < jnp.maximum(found, 1)
    phi = jnp.where(found > 0, phi0[None, :] + ends[index], phi0[None, :])
    return phi, valid


def lumped_minima(field, rotation, P, Q, count: int, iterations: int = 12):
    r"""Up to `count` distinct local minima of $E_L$, lowest first.

    Returns `(phi, valid)`: `(count, n)` angles (rows past the number found repeat the
    first) and `(count,)` booleans (the first is always True: the lowest minimum found,
    or $\phi^0$ if Newton found none).
    """
    phi0, spring, lipschitz, starts, real = lumped_setup(field, rotation, P, Q, count)
    d = lumped_newton(P, Q, phi0, spring, lipschitz, starts.T, iterations)
    return lumped_select(P, Q, phi0, spring, real, d.T, count)


def lumped_newton_compacted(P, Q, phi0, spring, lipschitz, starts, real, iterations: int = 12):
    r"""[`lumped_newton`][] for a block of $B$ configurations at once, run only from their
    `real` starts: `P`, `Q` `(B, n, n)`, `phi0`, `spring` `(B, n)`, `lipschitz` `(B,)`,
    `starts` `(B, S, n)`, `real` `(B, S)`. Returns the `(B, S, n)` ends (a start that is not
    real is returned as it is; [`lumped_select`][] never reads it).

    Most configurations have one or two discrete grid minima of the $S = 8$ rows picked
    (measured on 4 096 random actuations: 1.8 on the paper robot, 2.8 on the staggered test
    robot), so Newton on all $BS$ rows is mostly spent on fillers. Here the real starts of
    the block are gathered, in order, into rounds of $B$ (as many as they fill) with their
    configurations' coefficients, and each round runs the same Newton steps; the ends are
    those of Newton on every row, row for row. Where the real rows would fill more than
    half of the $S$ rounds, one round runs over all rows instead."""
    B, S, n = starts.shape
    flat = real.reshape(-1)
    total = jnp.sum(flat)
    # The real rows first, in order; the fill never lands (the scatter below drops it).
    order = jnp.nonzero(flat, size=B * S, fill_value=0)[0]
    ends = starts.reshape(B * S, n)

    def one_round(width, r, ends):
        """Newton on the real rows `r width` to `(r + 1) width` (in `order`)."""
        slots = jax.lax.dynamic_slice(order, (r * width,), (width,))
        taken = r * width + jnp.arange(width) < total
        config = slots // S
        per = lambda v: jnp.moveaxis(v[config], 0, -1)  # noqa: E731 (..., width) per start
        d = lumped_newton(
            per(P), per(Q), per(phi0), per(spring), lipschitz[config], ends[slots].T, iterations
        )
        target = jnp.where(taken, slots, B * S)
        return ends.at[target].set(d.T, mode="drop")

    rounds = (total + B - 1) // B

    def rounds_of_b(ends):
        def body(carry):
            r, ends = carry
            return r + 1, one_round(B, r, ends)

        return jax.lax.while_loop(lambda c: c[0] < rounds, body, (jnp.int32(0), ends))[1]

    # Where the real rows fill more than half the rounds (e.g. four tubes, whose 512-point
    # grid has many minima), one round over all rows: a round's fixed cost is its kernels.
    ends = jax.lax.cond(2 * rounds > S, lambda ends: one_round(B * S, 0, ends), rounds_of_b, ends)
    return ends.reshape(B, S, n)


def retry_shifts(num_tubes: int, dtype) -> np.ndarray:
    """The fallback starts' base-angle shifts, in order: each outer tube alone by
    $\\pm\\pi/2, \\pm\\pi/4, \\pm3\\pi/4$."""
    rows = []
    for angle in (np.pi / 2, np.pi / 4, 3 * np.pi / 4):
        for j in range(1, num_tubes):
            for sign in (1.0, -1.0):
                row = np.zeros(num_tubes)
                row[j] = sign * angle
                rows.append(row)
    return np.asarray(rows, dtype=dtype).reshape(-1, num_tubes)


#: The first start is polished on `COARSE_STEPS` Runge--Kutta steps per section by
#: `COARSE_SCHEDULE[loaded] = (newton, chord)` steps: Newton steps, then chord steps
#: with the last Newton step's Jacobian (no tangents; at least one Newton step comes
#: first). Measured in one process against three Newton steps (6 000 random actuations
#: unloaded, 4 000 under the benchmarks' tip force): 1.02x / 1.19x / 1.15x throughput
#: unloaded (paper / staggered / helical), the fine Newton steps per configuration about
#: the same (4.60 / 1.77 / 1.13 -> 4.54 / 1.86 / 1.22), and 1.04x / 1.05x / 1.10x loaded;
#: the same equilibria to 6e-14 m but one loaded helical actuation, now on a stable one of
#: lower potential energy. Under loads the first Jacobian, at the guessed base moment, is
#: too far from the root's for three chord steps (staggered: 2.81 -> 4.01 fine steps).
COARSE_STEPS = 2
COARSE_SCHEDULE = {False: (1, 3), True: (2, 2)}
#: The largest relative last step of a coarse polish that is kept. (0.1 sent one of 6 000
#: random actuations of the four-tube benchmark robot from its first start's stable root to
#: a fallback's of higher energy.)
COARSE_ACCEPT = 1e-2

#: A block of first starts is polished on the fine discretisation too (`coarse_polish`'s
#: `fine`) where its [`coupling_angle`][] exceeds this, rad. The coarse root's distance from
#: the fine one grows steeply with it: measured on 600 random actuations of each benchmark
#: robot (relative, median), 2e-3 on the paper robot (1.57 rad: its three curved tubes
#: overlap along their whole length), 2e-9 to 3e-7 over the quartiles of the staggered test
#: robot's (0.11--0.59 rad) and 1e-11 to 2e-8 over the four-tube robot's (0.13--0.49 rad).
#: Newton on the fine discretisation needs a third step from a start farther than about
#: 5e-4.
STRONG_COUPLING = 1.0
#: The polish of strongly coupled blocks: `(newton, chord)` coarse steps before its fine
#: chord step, which takes the last Newton step's Jacobian (one at the rigid guess, as in
#: `COARSE_SCHEDULE`, was too far from the root: 2.33 fine Newton steps per first start
#: against 2.11 on 2 000 actuations of the paper robot). Under loads, `COARSE_SCHEDULE`'s
#: steps, then the fine one: the paper robot under the benchmarks' tip force (2 000
#: actuations, one core) took 3.06 fine Newton steps per configuration instead of 3.88, and
#: 132.4 instead of 144.3 us per actuation.
FINE_SCHEDULE = {False: (2, 0), True: (2, 2)}
#: The largest relative fine chord step of such a polish that is kept: where the coarse
#: Newton steps have not settled, the fine chord step goes on from them. Measured on 2 000
#: random actuations of the paper robot: 2.11 fine Newton steps per first start, against
#: 2.29 with `COARSE_ACCEPT`, and on 10 000 (4 000 under the benchmarks' tip force) the same
#: equilibria as without the fine step, to 1.9e-14 m.
FINE_ACCEPT = 0.1


def coupling_angle(secs) -> Float[Array, ""]:
    r"""The largest, over the sections, of the second-largest bending angle of the tubes
    present, rad: $\max_k \ell_k\,\kappa^{(2)}_k$, with $\ell_k$ the section's length and
    $\kappa^{(2)}_k$ the second-largest of its tubes' curvature bounds. The tubes' torsion
    is coupled through products of two curvatures ($w_iu_{iy}$ in `_vector_field`), so this
    is what the shooting problem's discretisation error grows with (a section with one
    curved tube bends the backbone without twisting it). 0 for one tube."""
    if secs.rate.shape[-1] < 2:
        return jnp.zeros((), secs.rate.dtype)
    length = jnp.maximum(secs.upper - secs.lower, 0.0)
    rates = jnp.sort(secs.present * secs.rate, axis=-1)
    return jnp.max(length * rates[..., -2])


def coupling_bound(robot) -> float:
    r"""An upper bound of [`coupling_angle`][] over every actuation of `robot`: the
    second-largest over the tubes of $\int(|\kappa_i| + |\tau_i|)\,d\sigma$, rad (a
    section's length times a tube's rate there is at most that tube's share of it). `inf`
    where it is not known before tracing: a traced robot, or a tube whose precurvature is
    not piecewise constant."""
    if robot.num_tubes < 2:
        return 0.0
    angles = []
    for tube in robot.tubes:
        prec = tube.precurvature
        leaves = (prec.starts, prec.curvatures, prec.torsions, tube.length)
        if not prec.is_piecewise_constant or any(isinstance(v, jax.core.Tracer) for v in leaves):
            return float("inf")
        angles.append(float(piecewise_angle(prec, np.asarray(tube.length), np, torsion=True)))
    return sorted(angles)[-2]


def coarse_integrator(integrator):
    """The coarse discretisation of the polish and the screen: `COARSE_STEPS` steps per
    section of `integrator` where it is a [`FixedSteps`][] (its solver and
    `stored_stages`), Tsit5 otherwise. (Its `substeps` are 1.)"""
    if isinstance(integrator, FixedSteps):
        return dataclasses.replace(integrator, steps=COARSE_STEPS)
    return FixedSteps(steps=COARSE_STEPS)


def coarse_polish(field, rotation, secs, x, integrator, active=None, fine=None):
    r"""`x` moved by a few Newton and chord steps on a coarse discretisation
    (`COARSE_STEPS` Tsit5 steps per section, `COARSE_SCHEDULE`), or `x` itself where
    they did not settle. With `fine = substeps` (of `integrator`, the fine discretisation),
    the coarse steps of `FINE_SCHEDULE` instead and then one chord step on the fine
    discretisation, kept where it is finite and below `FINE_ACCEPT` relative: measured on
    2 000 random actuations of the paper robot, the coarse root lay 2.5e-3 (median) from the
    fine one and the fine chord step's end 2.7e-5, and Newton then took 2.11 fine steps
    from the first start instead of 2.90.

    The coarse problem's root lies close to the fine one's (measured: within 1e-4
    relative on the paper robot, 1e-6 on the staggered and helical robots of the
    benchmarks), so Newton on the fine discretisation needs about two steps from it
    instead of four from the rigid guess. A coarse Newton step costs a third of a fine one
    on the paper robot (6 steps per section) and about as much where steps per section give
    few (the staggered robot), so after the first the polish takes chord steps, which
    integrate no tangents. The coarse steps are those of `integrator` where it is a
    [`FixedSteps`][] (its solver and `stored_stages`), with `steps=COARSE_STEPS`; Tsit5
    otherwise."""
    coarse = coarse_integrator(integrator)
    tol = jnp.asarray(1e-12, x.dtype)

    def relative(new, delta):
        return jnp.max(jnp.abs(delta) / (1.0 + jnp.abs(new)))

    def body(_, carry):
        y, ok, _, _ = carry
        new, _, finite, _, _, delta, jac = newton_step(
            field, rotation, y, secs, coarse, 1, tol, tol, active, energy=False, stack_last=True
        )
        # A step that is not finite makes the polish void: `x` is returned, not `new`.
        return new, ok & finite, relative(new, delta), jac

    def chord(_, carry):
        y, ok, _, jac = carry
        new, finite, delta = chord_step(field, rotation, y, secs, coarse, 1, jac, active)
        return new, ok & finite, relative(new, delta), jac

    k = x.shape[0]
    start = (x, jnp.ones((), bool), jnp.full((), jnp.inf, x.dtype), jnp.eye(k, dtype=x.dtype))
    newton, chords = (COARSE_SCHEDULE if fine is None else FINE_SCHEDULE)[field.loaded]
    carry = jax.lax.fori_loop(0, newton, body, start)
    y, ok, last, jac = jax.lax.fori_loop(0, chords, chord, carry)
    if fine is not None:
        # The fine chord step is the polish's last: it decides whether the polish is kept.
        y, finite, delta = chord_step(field, rotation, y, secs, integrator, fine, jac, active)
        return jnp.where(ok & finite & (relative(y, delta) < FINE_ACCEPT), y, x)
    return jnp.where(ok & (last < COARSE_ACCEPT), y, x)


def start_table(field, rotation, secs, integrator, substeps, count: int, active=None):
    """Every start of the branch choice for one configuration.

    Returns `(table, primary)`: `(count + fallbacks, unknowns)` guesses — the rigid guesses
    at the lumped model's minima (lowest first; `primary` of them are real) and then at the
    fallback shifts of $\\phi^0$ — with zero moment unknowns when loaded. (The polished
    tables of [`solve_batch`][] come from [`start_tables`][].)
    """
    P, Q = coefficients(field, secs, integrator, substeps, active)
    phi, valid = lumped_minima(field, rotation, P, Q, count)
    return _table(field, rotation, secs, integrator, active, P, Q, phi, valid, False)


def start_tables(
    problem, configs, integrator, substeps, count: int, active=None, polish: bool = False
):
    """[`start_table`][] for a block of configurations at once: `configs` are `(B,)`
    indices and `problem(e)` gives `(field, rotation, secs)` of one. With `polish`, each first
    start is moved by [`coarse_polish`][], on the fine discretisation too where any
    configuration's [`coupling_angle`][] exceeds `STRONG_COUPLING`. The same tables, with
    the lumped search's Newton steps run only from real starts
    ([`lumped_newton_compacted`][]). Measured on 4 096 random actuations in blocks of 128
    (one XLA device), the start table with the coarse polish took 30.3 -> 21.1 us per
    actuation on the paper robot and 47.8 -> 41.1 us on the staggered test robot; in
    alternating processes `solve_batch` ran 1.2x / 1.1x faster (1e4 actuations, two
    devices; README, *Speed*), the four-tube robot's the same."""

    def setup(e):
        field, rotation, secs = problem(e)
        P, Q = coefficients(field, secs, integrator, substeps, active)
        return (P, Q) + lumped_grid(field, rotation, P, Q)

    P, Q, phi0, spring, lipschitz, grid, key = jax.vmap(setup)(configs)
    # The block's picks at once (one branch for the whole block).
    pick, real = grid_minima(key, 2 * count)
    starts = jnp.take_along_axis(grid, pick[..., None], axis=1)
    ends = lumped_newton_compacted(P, Q, phi0, spring, lipschitz, starts, real)

    def finish(fine, e, P, Q, phi0, spring, real, ends):
        field, rotation, secs = problem(e)
        phi, valid = lumped_select(P, Q, phi0, spring, real, ends, count)
        return _table(field, rotation, secs, integrator, active, P, Q, phi, valid, polish, fine)

    def tables(fine):
        return jax.vmap(functools.partial(finish, fine))(configs, P, Q, phi0, spring, real, ends)

    if not polish:
        return tables(None)
    # The whole block polishes on the fine discretisation or none of it does: a branch of
    # the block, since under `vmap` a per-configuration branch would run both sides.
    coupling = jax.vmap(lambda e: coupling_angle(problem(e)[2]))(configs)
    strong = jnp.any(coupling > STRONG_COUPLING)
    return jax.lax.cond(strong, lambda: tables(substeps), lambda: tables(None))


def _table(field, rotation, secs, integrator, active, P, Q, phi, valid, polish, fine=None):
    phi0 = actuator_angles(field, rotation)
    shifts = jnp.asarray(retry_shifts(field.n, phi0.dtype))
    angles = jnp.concatenate([phi, phi0[None, :] + shifts])
    zetas = rigid_guess(field, P, Q, angles)
    if field.loaded:
        moment = jnp.broadcast_to(base_moment_guess(field), (zetas.shape[0], 2))
        zetas = jnp.concatenate([zetas, moment], axis=1)
    if polish:
        polished = coarse_polish(field, rotation, secs, zetas[0], integrator, active, fine)
        zetas = zetas.at[0].set(polished)
    return zetas, jnp.sum(valid)


def base_moment_guess(field):
    r"""The bending moment unknowns for the loads acting on the *straight* robot:
    $m(0) = l + e_3\times\big(\ell_1 f + g\sum_i\rho_iA_i\ell_i^2/2\big)$ (the moment of
    the loads about the base, first order in the deflection), over $\sum E_iI_i$."""
    loads = field.loads
    reach = jnp.maximum(field.tips, 0.0)
    lever = combined_force(
        None if loads.tip_force is None else reach[0] * loads.tip_force,
        loads.gravity,
        jnp.sum(field.line_mass * reach**2) / 2,
    )
    moment = jnp.stack([-lever[1], lever[0]])
    if loads.tip_moment is not None:
        moment = moment + loads.tip_moment[:2]
    return moment / jnp.sum(field.EI)
