r"""Elastic stability of an equilibrium: the Jacobi (conjugate-point) test.

**Energy.** In the twist angles $\psi = (\psi_1, \dots, \psi_n)$ the equilibrium minimises

$$E[\psi] = \sum_i \frac{G_iJ_i}{2\,(-\beta_i)}\big(\psi_i(0) - \alpha_i\big)^2
+ \int_0^{\ell} \sum_i \tfrac12 G_iJ_i(\psi_i' - \tau_i)^2 + B(\psi, s)\,ds,$$

the first sum being the straight transmissions behind $s = 0$ (torsion springs) and $B$
the bending energy minimised pointwise over the common curvature (see `_vector_field`).
An equilibrium is *stable* when the second variation
$\delta^2E[\eta] = \sum_i \frac{G_iJ_i}{-\beta_i}\eta_i(0)^2 + \int \eta'^\top K\eta' +
\eta^\top B_{\psi\psi}\,\eta\,ds$, $K = \mathrm{diag}(G_iJ_i)$, is positive definite
(a strict local minimum; a zero or negative eigenvalue means the robot will snap).

**Jacobi fields.** The linearisation of the shooting map about the equilibrium,
$Y(s) = \partial\psi(s)/\partial\zeta$, $M(s) = \partial m(s)/\partial\zeta$ (with $\zeta$
the base twist rates), solves the Jacobi equations (the linearised Euler--Lagrange
equations) and satisfies the linearised base condition by construction. A non-zero
$\eta = Y(s)\,c$ is a zero mode of the problem *truncated at* $\ell$ (all tubes present at
$\ell$ free there, the others free at their own tips) iff $M(\ell)\,c = 0$.

**Test.** Near $\ell = 0$ only the positive-definite transmission springs and torsion count,
so the truncated problem is stable, and $\partial r/\partial\zeta = I$ for the normalised
moments $r = m/(GJ)$. Because $K$ is positive definite (Legendre's strong condition), the
Morse index theorem says the number of negative eigenvalues of $\delta^2E$ on $[0, \ell]$
equals the number of *focal points* $\ell' < \ell$ with $\det M(\ell') = 0$, counted with
multiplicity, and it only grows with $\ell$. Hence

$$\text{stable} \iff \mu(\ell) = \det\frac{\partial r(\ell)}{\partial\zeta} > 0
\quad\text{for all } \ell \in (0, \ell_1],$$

the conjugate-point test of Gilbert, Hendrick & Webster ("Elastic stability of concentric
tube robots: a stability measure and design test", T-RO 2016) and Ha, Park & Dupont
(TBME 2016), here for any number of tubes, staggered ends and transmissions. $\mu(\ell_1)$
is also the determinant of the Jacobian of the shooting residual at the root: it vanishes
exactly where equilibria fold.

**Margin.** `stability_margin` $= \min_\ell \mu(\ell)$ over the saved arc lengths; it is 1
for a straight robot, positive iff the solution is stable, and differentiable almost
everywhere (a minimum of smooth functions), so a design optimiser can push it away from
zero. For two fully overlapping tubes at the planar solution with relative rotation $\pi$
it equals $\cos(\sqrt\lambda L) - \sqrt\lambda L_t\sin(\sqrt\lambda L)$ in the notation of
[`two_tube_stability_parameter`][].

**With loads** the unknowns $x$ gain the bending moment at the base, and the test reads the
tip conditions $c$ of `_shooting` along $s$: $\mu(\ell) = \det\partial c(y(\ell))/
\partial x$, the Jacobian of the conditions the robot would have to satisfy if it ended at
$\ell$ with the same tip moment, with respect to the base unknowns (Ha, Park & Dupont,
"Elastic stability of concentric tube robots subject to external loads", TBME 2016). It is
1 at $\ell = 0$ and equals the Newton Jacobian's determinant at $\ell = \ell_1$, so it
vanishes where loaded equilibria fold. At zero load it reduces exactly to the unloaded
$\mu$: the load-free moment is a constant world vector, so in coordinates that split the
unknowns into torsions with zero net torque and the three components of $m(0)$ the
Jacobian is block-triangular with a rotation (determinant 1) in the moment block.

**Even numbers of focal points.** $\mu$ keeps its sign where two focal points coincide
(a round column past Euler's load buckles in both bending planes at once: $\mu =
\cos^2 k\ell$). At the root the index is also read from the *boundary form* $H$ of
`_shooting.boundary_form`, the Hessian of the potential energy on the family of shooting
solutions; a negative eigenvalue there is a direction of negative second variation, so
the equilibrium is unstable whatever $\mu$ says. The margin is then $H$'s smallest pivot
(scaled to a unit diagonal, in $[-1, 0)$). A dead tip moment has no potential, so with one
only $\mu$ is read. With loads the form needs the frame's tangents, which the search's
Newton passes do not integrate (they carry the loads in the moving frame instead, see
`_vector_field`), so there the search's choice of a stable start reads $\mu$ alone, and the
reported margin (from the pass at the root) reads both.

**Where it is computed.** The Jacobi fields are the tangents of the variational
equations that Newton's method integrates anyway (`_shooting.shoot`): the margin is folded
over the saved points of that pass, so it costs nothing extra during a search and one
pass with tangents at the root. On unloaded robots of two or three tubes those passes carry
the $n - 1$ tangents that keep the net base torque (`_shooting.torque_free_directions`):
the net torque is a first integral, so their first $n - 1$ conditions give the same
$\mu(\ell)$, and the boundary form is read on those directions (its negative eigenvalues
there are negative directions of $\delta^2E$ all the same).
"""

import jax.numpy as jnp

from ._custom_types import Scalar
from ._robot import Robot


def two_tube_stability_parameter(robot: Robot) -> Scalar:
    r"""$\lambda = \frac{E_1I_1E_2I_2\,\kappa_1\kappa_2}{E_1I_1 + E_2I_2}
    \left(\frac{1}{G_1J_1} + \frac{1}{G_2J_2}\right)$, 1/m^2, for a two-tube robot whose
    tubes have constant curvatures $\kappa_1, \kappa_2$ over their curved parts.

    For equal tubes $\lambda = (1 + \nu)\kappa_1\kappa_2$. Two fully overlapping curved
    tubes of length $L$ with straight transmissions of effective length
    $L_t = (|\beta_1|/G_1J_1 + |\beta_2|/G_2J_2)/(1/G_1J_1 + 1/G_2J_2)$ have a unique
    (and stable) equilibrium at every rotation iff
    $\sqrt\lambda\,L_t\tan(\sqrt\lambda L) < 1$ (with $\sqrt\lambda L < \pi/2$), which is
    $\lambda L^2 < (\pi/2)^2$ without transmissions (Gilbert et al., T-RO 2016). See
    [`two_tube_snap_free`][].
    """
    if robot.num_tubes != 2:
        raise ValueError(
            f"two_tube_stability_parameter: needs a 2-tube robot; got {robot.num_tubes} tubes."
        )
    kappas = []
    for k, tube in enumerate(robot.tubes):
        prec = tube.precurvature
        if not prec.is_piecewise_constant:
            raise ValueError(
                f"two_tube_stability_parameter: tube {k + 1} must have a piecewise-constant "
                f"precurvature (Arc or Piecewise); got {type(prec).__name__}."
            )
        kappas.append(prec.curvatures[-1] if prec.starts.shape[0] else jnp.zeros(()))
    EI, GJ = robot.bending_stiffness, robot.torsional_stiffness
    return EI[0] * EI[1] * kappas[0] * kappas[1] / (EI[0] + EI[1]) * (1 / GJ[0] + 1 / GJ[1])


def two_tube_snap_free(robot: Robot, translation=None, *, curved_length=None) -> Scalar:
    r"""The closed-form design test for two tubes whose curved parts overlap fully.

    Returns the signed margin $\cos(\sqrt\lambda L) - \sqrt\lambda\,L_t\sin(\sqrt\lambda L)$,
    positive iff the design has a unique, stable equilibrium at every rotation (so it
    never snaps), i.e. iff $\sqrt\lambda\,L_t\tan(\sqrt\lambda L) < 1$ with
    $\sqrt\lambda L < \pi/2$. $L$ is `curved_length` (default: the shorter curved part, the
    tips being assumed together) and $L_t$ the effective transmission length of
    `translation` (default zero). Past $\sqrt\lambda L = \pi$ the value is continued as
    $-1 - (\sqrt\lambda L - \pi)$ so that it stays negative. Differentiable in the design.
    """
    lam = two_tube_stability_parameter(robot)
    root = jnp.sqrt(jnp.abs(lam))
    GJ = robot.torsional_stiffness
    if curved_length is None:
        curved_length = jnp.minimum(
            *[
                t.length - (t.precurvature.starts[-1] if t.precurvature.starts.shape[0] else 0.0)
                for t in robot.tubes
            ]
        )
    if translation is None:
        translation = jnp.zeros(2, GJ.dtype)
    translation = jnp.asarray(translation, GJ.dtype)
    L_t = jnp.sum(-translation / GJ) / jnp.sum(1 / GJ)
    x = root * curved_length
    # The product form avoids the tangent's pole at pi/2; between pi/2 and pi it is
    # negative by itself.
    value = jnp.cos(x) - root * L_t * jnp.sin(x)
    return jnp.where(x < jnp.pi, value, -1.0 - (x - jnp.pi))
