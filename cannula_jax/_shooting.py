r"""Newton shooting on the torsional moments at the constraint point.

**Unknowns.** $\zeta_i = u_{iz}(0) - \tau_i(0) = m_i(0)/(G_iJ_i)$ for every tube, 1/m.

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

**Residual.** $r_i(\zeta) = m_i(\ell_i)/(G_iJ_i)$, read at the end of the integration
(tube $i$'s moment is frozen beyond its tip). $n$ equations, $n$ unknowns; Newton's method
(`optimistix.Newton`) with forward-mode linearisation through the integrator, and
implicit differentiation of the root for derivatives with respect to the design and the
actuation.

**Initial guess.** Torsionally rigid tubes ($GJ \to \infty$) keep $\psi_i(s) = \alpha_i +
\int \tau_i$; integrating $m_i' = -E_iI_i\kappa_iu_{iy}$ along that shape and asking for
$m_i(\ell_i) = 0$ gives $\zeta_i^{(0)} = \frac{1}{G_iJ_i}\int_0^{\ell_i} E_iI_i\kappa_iu_{iy}\,ds$,
exact to first order in $1/GJ$.
"""

import functools

import jax
import jax.numpy as jnp
import optimistix as optx

from ._custom_types import TubeVector
from ._integrator import AbstractIntegrator, integrate
from ._robot import Robot, sections
from ._vector_field import SectionData, ShootingState, section_data, shooting_field


def stacked_sections(robot: Robot, translation: TubeVector) -> SectionData:
    cut = sections(robot, translation)
    return jax.vmap(lambda lo, up, pr: section_data(robot, translation, lo, up, pr))(
        cut.lower, cut.upper, cut.present
    )


def base_twist(robot: Robot, rotation, translation, zeta) -> TubeVector:
    """$\\psi_i(0)$ from the base rotation and the transmission's twist."""
    builtin = jnp.stack(
        [
            tube.precurvature.torsion_integral(-translation[i]).astype(zeta.dtype)
            for i, tube in enumerate(robot.tubes)
        ]
    )
    return rotation - translation * zeta + builtin


def _make_args(robot, translation):
    return lambda section: (robot, translation, section)


def residual(zeta, args) -> TubeVector:
    robot, rotation, translation, integrator, secs = args
    GJ = robot.torsional_stiffness
    psi0 = base_twist(robot, rotation, translation, zeta)
    y0 = ShootingState(cos=jnp.cos(psi0), sin=jnp.sin(psi0), torque=GJ * zeta)
    y1, _ = integrate(
        integrator, shooting_field, y0, secs, _make_args(robot, translation), save=False
    )
    return y1.torque / GJ


def rigid_guess(robot, rotation, translation, integrator, secs) -> TubeVector:
    zero = jnp.zeros_like(rotation)
    psi0 = base_twist(robot, rotation, translation, zero)
    y0 = ShootingState(cos=jnp.cos(psi0), sin=jnp.sin(psi0), torque=zero)
    field = functools.partial(shooting_field, rigid=True)
    y1, _ = integrate(integrator, field, y0, secs, _make_args(robot, translation), save=False)
    return -y1.torque / robot.torsional_stiffness


def find_root(
    robot: Robot,
    rotation,
    translation,
    guess,
    integrator: AbstractIntegrator,
    secs: SectionData,
    rtol: float,
    atol: float,
    max_steps: int,
):
    args = (robot, rotation, translation, integrator, secs)
    solver = optx.Newton(rtol=rtol, atol=atol)
    return optx.root_find(
        residual,
        solver,
        guess,
        args=args,
        max_steps=max_steps,
        throw=False,
        adjoint=optx.ImplicitAdjoint(),
    )
