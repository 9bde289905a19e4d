r"""The equilibrium ODE of Rucker & Webster (2009), in absolute twist angles.

Let tube $i$ have material frame $R_i = R\,R_z(\psi_i - \psi_1)$, with $R = R_1$ the
backbone frame (the innermost tube's material frame). Minimising the bending energy
pointwise over the common bending curvature (the paper's completion of the square,
Eq. (3), $\omega = \alpha$) gives, in the frame that has turned by $-\psi_i$ about $e_3$
from tube $i$'s,

$$\begin{bmatrix} M_x \\ M_y \end{bmatrix} = \frac{1}{\sum_j E_jI_j}\sum_j E_jI_j\,\kappa_j
\begin{bmatrix}\cos\psi_j \\ \sin\psi_j\end{bmatrix},\qquad
\begin{bmatrix} u_{ix} \\ u_{iy}\end{bmatrix} = R_z(-\psi_i)
\begin{bmatrix} M_x \\ M_y\end{bmatrix},$$

the sums running over the tubes present at $s$. The torsional moment of tube $i$,
$m_i = G_iJ_i(u_{iz} - \tau_i)$, and its twist angle $\psi_i$ ($\psi_i' = u_{iz}$) then obey
the Euler--Lagrange equations of the reduced energy (the paper's Eq. (4)--(6), written
for all $n$ tubes rather than $n-1$ relative angles):

$$\psi_i' = \tau_i + \frac{m_i}{G_iJ_i}, \qquad m_i' = -E_iI_i\,\kappa_i\,u_{iy}.$$

For circular tubes, eliminating $m_i$ and taking differences $\theta_i = \psi_i - \psi_n$
gives back the paper's Eq. (5) exactly, $\ddot\theta = T^{-1} f(\theta)$; with
torsion the $\dot\tau$ forcing appears through $\psi_i' = \tau_i + m_i/(G_iJ_i)$ without
differentiating $\tau$. Summing $m_i'$ over the tubes gives
$\sum_i E_iI_i\kappa_i u_{iy} = 0$, so the total torsional moment is conserved.

The backbone follows $R' = R\,\widehat{u_1}$, $p' = R e_3$, with
$u_1 = (u_{1x}, u_{1y}, \psi_1')$, and the elastic energy density is
$\sum_i \tfrac12 E_iI_i\left[(u_{ix}-\kappa_i)^2 + u_{iy}^2\right] + \tfrac12 m_i^2/(G_iJ_i)$.
A tube that has ended is absent: its stiffness drops out and its $\psi_i, m_i$ freeze.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Array, Float, Scalar, TubeVector
from ._robot import Robot


class ShootingState(eqx.Module):
    r"""The part of the state that the boundary value problem needs.

    Each tube's twist enters the field only through $\cos\psi_i$ and $\sin\psi_i$, so
    these are integrated directly ($(\cos\psi)' = -\sin\psi\,\psi'$, ...): the field then
    has no transcendental functions, which makes it several times cheaper.
    """

    cos: TubeVector
    sin: TubeVector
    torque: TubeVector  # m_i = GJ_i (u_iz - tau_i), N m


class FullState(eqx.Module):
    """The shooting state plus the twist angles, the backbone pose and the energy."""

    twist: TubeVector  # psi_i, rad
    cos: TubeVector
    sin: TubeVector
    torque: TubeVector
    position: Float[Array, " 3"]
    rotation: Float[Array, "3 3"]
    energy: Scalar


class SectionData(eqx.Module):
    """What is fixed on one section: its ends, which tubes are present, precurvatures."""

    lower: Scalar
    upper: Scalar
    present: Float[Array, " tubes"]
    kappa: TubeVector  # precurvature at the section's middle (used by constant pieces)
    tau: TubeVector


def section_data(robot: Robot, translation, lower, upper, present) -> SectionData:
    middle = 0.5 * (lower + upper)
    kappas, taus = [], []
    for i, tube in enumerate(robot.tubes):
        k, t = tube.precurvature(middle - translation[i])
        kappas.append(k)
        taus.append(t)
    return SectionData(
        lower=lower,
        upper=upper,
        present=present.astype(lower.dtype),
        kappa=jnp.stack(kappas).astype(lower.dtype),
        tau=jnp.stack(taus).astype(lower.dtype),
    )


def precurvature_at(robot: Robot, translation, s, section: SectionData):
    r"""$(\kappa_i, \tau_i)$ of every tube at backbone arc length `s` on `section`."""
    if all(t.precurvature.is_piecewise_constant for t in robot.tubes):
        return section.kappa, section.tau
    kappas, taus = [], []
    for i, tube in enumerate(robot.tubes):
        if tube.precurvature.is_piecewise_constant:
            kappas.append(section.kappa[i])
            taus.append(section.tau[i])
        else:
            k, t = tube.precurvature.section_value(
                s - translation[i], section.lower - translation[i], section.upper - translation[i]
            )
            kappas.append(jnp.asarray(k, dtype=section.kappa.dtype))
            taus.append(jnp.asarray(t, dtype=section.tau.dtype))
    return jnp.stack(kappas), jnp.stack(taus)


def _bending(EI, kappa, present, cos, sin):
    """Bending curvature of every tube in its own frame, $(u_{ix}, u_{iy})$."""
    # The exact solution keeps cos^2 + sin^2 = 1; a Runge-Kutta step does only to its
    # order, and far from the root (huge twist rates) the amplitude can run away. Using
    # the normalised pair changes nothing on the exact solution and keeps every Newton
    # iterate finite.
    norm = jax.lax.rsqrt(cos**2 + sin**2)
    cos, sin = cos * norm, sin * norm
    weight = present * EI * kappa
    total = jnp.sum(present * EI)
    # A zero-length section past the innermost tip has no tube at all.
    total = jnp.where(total > 0, total, jnp.ones_like(total))
    mx = jnp.sum(weight * cos) / total
    my = jnp.sum(weight * sin) / total
    ux = cos * mx + sin * my
    uy = -sin * mx + cos * my
    return ux, uy


def shooting_field(s, y: ShootingState, args, *, rigid: bool = False) -> ShootingState:
    r"""$((\cos\psi)', (\sin\psi)', m')$. With `rigid=True` the tubes are torsionally
    rigid ($GJ \to \infty$), which gives the first-order initial guess."""
    robot, translation, section = args
    EI, GJ = robot.bending_stiffness, robot.torsional_stiffness
    kappa, tau = precurvature_at(robot, translation, s, section)
    _, uy = _bending(EI, kappa, section.present, y.cos, y.sin)
    rate = section.present * (tau if rigid else tau + y.torque / GJ)
    return ShootingState(
        cos=-y.sin * rate, sin=y.cos * rate, torque=-section.present * EI * kappa * uy
    )


def full_field(s, y: FullState, args) -> FullState:
    """The shooting field plus twist angles, backbone kinematics and energy density."""
    robot, translation, section = args
    EI, GJ = robot.bending_stiffness, robot.torsional_stiffness
    kappa, tau = precurvature_at(robot, translation, s, section)
    present = section.present
    ux, uy = _bending(EI, kappa, present, y.cos, y.sin)
    rate = tau + y.torque / GJ
    u1 = jnp.stack([ux[0], uy[0], rate[0]])
    denergy = jnp.sum(present * (0.5 * EI * ((ux - kappa) ** 2 + uy**2) + 0.5 * y.torque**2 / GJ))
    rate = present * rate
    return FullState(
        twist=rate,
        cos=-y.sin * rate,
        sin=y.cos * rate,
        torque=-present * EI * kappa * uy,
        position=y.rotation[:, 2],
        rotation=y.rotation @ hat(u1),
        energy=denergy,
    )


def hat(u: Float[Array, " 3"]) -> Float[Array, "3 3"]:
    r"""The skew matrix $\hat u$ with $\hat u v = u \times v$."""
    zero = jnp.zeros_like(u[0])
    return jnp.stack(
        [
            jnp.stack([zero, -u[2], u[1]]),
            jnp.stack([u[2], zero, -u[0]]),
            jnp.stack([-u[1], u[0], zero]),
        ]
    )


def rotation_z(angle: Scalar) -> Float[Array, "3 3"]:
    """Rotation by `angle` about $e_3$."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])]
    )
