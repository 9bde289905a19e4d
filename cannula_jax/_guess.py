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
spring of length $\ell_i = -\beta_i + \ell_i^+$ (the transmission plus the part beyond
$s = 0$; longer than the true compliance, so the model errs towards seeing several minima)
gives the energy of $n$ angles

$$E_L(\phi) = \sum_i \frac{G_iJ_i}{2\ell_i}(\phi_i - \phi_i^0)^2 + E_b(\phi).$$

For two equal, fully overlapping tubes it has several minima iff $\lambda L(L_t + L) > 1$,
a little before the exact threshold $\sqrt\lambda L_t\tan\sqrt\lambda L = 1$ (Gilbert et al.
2016) — which is the side to err on. Its local minima, found by Newton from a grid of
relative angles and sorted by $E_L$, are the starts of [`solve`][]'s branch choice: the
rigid guesses $\zeta^{(0)}(\phi^*)$ at each minimum $\phi^*$. Where $E_L$ has one minimum
(most configurations) one Newton solve suffices.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from ._integrator import integrate
from ._shooting import base_twist, det, eliminate
from ._vector_field import State


def coefficients(field, secs, integrator, substeps, active=None):
    """$P$, $Q$ (`(n, n)`) of the rigid bending energy."""

    def f(s, y, section):
        rigid, _ = y
        d_rigid = field(s, rigid, section, rigid=True)
        kappa, _ = field.precurvature(s, section)
        w, total = field.weights(kappa, section)
        norm = jax.lax.rsqrt(rigid.cos**2 + rigid.sin**2)
        c, sn = rigid.cos * norm, rigid.sin * norm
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


def bending_energy(P, Q, phi):
    r"""$E_b(\phi)$ up to its constant."""
    d = phi[:, None] - phi[None, :]
    return -0.5 * jnp.sum(P * jnp.cos(d) - Q * jnp.sin(d))


def bending_gradient(P, Q, phi):
    r"""$\partial E_b/\partial\phi_i = \sum_j P_{ij}\sin(\phi_i - \phi_j) +
    Q_{ij}\cos(\phi_i - \phi_j)$."""
    d = phi[:, None] - phi[None, :]
    return jnp.sum(P * jnp.sin(d) + Q * jnp.cos(d), axis=1)


def bending_hessian(P, Q, phi):
    r"""$\partial^2 E_b/\partial\phi_i\partial\phi_k = \delta_{ik}\sum_{j\ne i}A_{ij} -
    (1 - \delta_{ik})A_{ik}$ with $A_{ij} = P_{ij}\cos(\phi_i-\phi_j) - Q_{ij}\sin(\phi_i -
    \phi_j)$."""
    d = phi[:, None] - phi[None, :]
    off = 1.0 - jnp.eye(phi.shape[0], dtype=phi.dtype)
    A = (P * jnp.cos(d) - Q * jnp.sin(d)) * off
    return jnp.diag(jnp.sum(A, axis=1)) - A


def rigid_guess(field, P, Q, phi):
    r"""$\zeta^{(0)}(\phi) = -\nabla E_b(\phi) / GJ$."""
    return -bending_gradient(P, Q, phi) / field.GJ


def actuator_angles(field, rotation):
    r"""$\phi^0_i = \alpha_i + \int_0^{-\beta_i}\tau_i$: the untwisted base angles."""
    return base_twist(field.robot, rotation, field.translation, jnp.zeros_like(rotation))


def relative_grid(num_tubes: int, per_tube: int) -> np.ndarray:
    """Offsets of tubes 2..n's angles on a grid over $(-\\pi, \\pi]$ (tube 1 at 0)."""
    angles = np.linspace(-np.pi, np.pi, per_tube, endpoint=False)
    rows = [np.concatenate([[0.0], c]) for c in itertools.product(angles, repeat=num_tubes - 1)]
    return np.asarray(rows).reshape(-1, num_tubes)


def grid_size(num_tubes: int) -> int:
    return {1: 1, 2: 8, 3: 6}.get(num_tubes, 4)


def lumped_minima(field, rotation, P, Q, count: int, iterations: int = 12):
    """Up to `count` distinct local minima of $E_L$, lowest first.

    Returns `(phi, valid)`: `(count, n)` angles (rows past the number found repeat the
    first) and `(count,)` booleans (the first is always True: the lowest minimum found,
    or $\\phi^0$ if Newton found none).
    """
    n = field.n
    phi0 = actuator_angles(field, rotation)
    dtype = phi0.dtype
    length = -field.translation + jnp.maximum(field.tips, 0.0)
    spring = field.GJ / jnp.maximum(length, 1e-3 * jnp.max(length))
    rho = jnp.sqrt(P**2 + Q**2) * (1.0 - jnp.eye(n, dtype=dtype))
    lipschitz = jnp.max(spring) + 2.0 * jnp.max(jnp.sum(rho, axis=1))

    def energy(d):
        return 0.5 * jnp.sum(spring * d**2) + bending_energy(P, Q, phi0 + d)

    def grad(d):
        return spring * d + bending_gradient(P, Q, phi0 + d)

    def hess(d):
        return jnp.diag(spring) + bending_hessian(P, Q, phi0 + d)

    def positive_definite(H):
        return jnp.all(
            jnp.stack(
                [det([[H[i, j] for j in range(k)] for i in range(k)]) > 0 for k in range(1, n + 1)]
            )
        )

    def newton(d, _):
        g, H = grad(d), hess(d)
        step, _ = eliminate(
            [[H[i, j] for j in range(n)] for i in range(n)], [g[i] for i in range(n)]
        )
        step = jnp.stack(step)
        step = jnp.where(positive_definite(H) & jnp.all(jnp.isfinite(step)), step, g / lipschitz)
        return d - jnp.clip(step, -0.5, 0.5), None

    starts = jnp.asarray(relative_grid(n, grid_size(n)), dtype)
    ends = jax.vmap(lambda d: jax.lax.scan(newton, d, None, length=iterations)[0])(starts)
    energies = jax.vmap(energy)(ends)
    g = jax.vmap(grad)(ends)
    scale = jnp.max(spring)
    minimum = jax.vmap(lambda d: positive_definite(hess(d)))(ends) & (
        jnp.max(jnp.abs(g), axis=1) < 1e-6 * scale
    )
    order = jnp.argsort(jnp.where(minimum, energies, jnp.inf))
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


def start_table(field, rotation, secs, integrator, substeps, count: int, active=None):
    """Every start of the branch choice for one configuration.

    Returns `(table, primary)`: `(count + fallbacks, unknowns)` guesses — the rigid guesses
    at the lumped model's minima (lowest first; `primary` of them are real) and then at the
    fallback shifts of $\\phi^0$ — with zero moment unknowns when loaded.
    """
    P, Q = coefficients(field, secs, integrator, substeps, active)
    phi, valid = lumped_minima(field, rotation, P, Q, count)
    phi0 = actuator_angles(field, rotation)
    shifts = jnp.asarray(retry_shifts(field.n, phi0.dtype))
    angles = jnp.concatenate([phi, phi0[None, :] + shifts])
    zetas = jax.vmap(lambda p: rigid_guess(field, P, Q, p))(angles)
    if field.loaded:
        moment = jnp.broadcast_to(base_moment_guess(field), (zetas.shape[0], 2))
        zetas = jnp.concatenate([zetas, moment], axis=1)
    return zetas, jnp.sum(valid)


def base_moment_guess(field):
    r"""The bending moment unknowns for the loads acting on the *straight* robot:
        $m(0) = l + e_3	imesig(\ell_1 f + g\sum_i
    ho_iA_i\ell_i^2/2ig)$ (the moment of the
        loads about the base, first order in the deflection), over $\sum E_iI_i$."""
    loads = field.loads
    reach = jnp.maximum(field.tips, 0.0)
    lever = reach[0] * loads.tip_force + loads.gravity * jnp.sum(field.line_mass * reach**2) / 2
    moment = loads.tip_moment[:2] + jnp.stack([-lever[1], lever[0]])
    return moment / jnp.sum(field.EI)
