r"""The equilibrium ODE: Rucker & Webster (2009), with the external loads of Rucker, Jones &
Webster (2010). Every equation of the model is written here, once, and serves every path:
the single solve, `vmap`, the batched lane engine, the stability test and the guesses.

**Frames.** Tube $i$'s material frame is $R_i = F\,R_z(\psi_i)$, where $\psi_i$ is its
absolute twist angle and $F(s)$ is the common *rotation-minimising* frame: $F(0) = I$ and
$F' = F\,\widehat{\Omega}$ with $\Omega = (M_x, M_y, 0)$ (no turn about the tangent). The
backbone frame of a [`Solution`][] is the innermost tube's, $R = F R_z(\psi_1)$; the
tangent is $F e_3 = R e_3$ and $p' = F e_3$.

**Bending.** In $F$'s axes tube $i$ bends with curvature $\Omega_{xy} = (M_x, M_y)$, i.e.
$(u_{ix}, u_{iy}) = R_z(-\psi_i)\,(M_x, M_y)$ in its own frame. The total bending moment
$\sum_i E_iI_i(\Omega_{xy} - \kappa_i(\cos\psi_i, \sin\psi_i))$ must equal the bending
part $\mu = (\mu_x, \mu_y)$ of the internal moment (in $F$'s axes), so

$$\begin{bmatrix} M_x \\ M_y \end{bmatrix} = \frac{1}{W}\Big(\mu + \sum_j w_j
\begin{bmatrix}\cos\psi_j \\ \sin\psi_j\end{bmatrix}\Big),\qquad w_j = E_jI_j\kappa_j,
\quad W = \sum_j E_jI_j,$$

the sums running over the tubes present at $s$. Without loads $\mu \equiv 0$ and this is
the paper's completion of the square (Eq. (3), $\omega = \alpha$).

**Torsion.** The tubes touch without friction, so contact carries no axial moment and each
tube's torsional moment $m_i = G_iJ_i(u_{iz} - \tau_i)$ obeys (the paper's Eqs. (4)--(6),
written for all $n$ tubes)

$$\psi_i' = \tau_i + \frac{m_i}{G_iJ_i}, \qquad m_i' = -w_i\,u_{iy}.$$

A tube that has ended is absent: its stiffness drops out and its $\psi_i, m_i$ freeze.

**Loads** (world frame). A tip force $f$ and moment $l$ on the innermost tip
$\ell_1$ and a line load $q_i = \rho_iA_i\,g$ on every tube where it lies at $s \ge 0$ give
the internal force in closed form, $n(s) = f + \sum_i q_i(\ell_i - s)_+$ (see `_loads`),
and the internal moment $m$ obeys $m' = -p' \times n$. In $F$'s axes, with
$m_F = F^\top m = (\mu_x, \mu_y, \sum_i m_i)$ and $n_F = F^\top n$:

$$\mu_x' = -M_y\,\textstyle\sum_i m_i + n_{F,y}, \qquad
\mu_y' = M_x\,\textstyle\sum_i m_i - n_{F,x}$$

(the axial component of $m' = -p'\times n$ is $\sum_i m_i'$ by the torsion equations, so it
is not integrated twice). Zero load keeps $\mu \equiv 0$ exactly.

**Loads in the moving frame.** The shooting needs $F$ only through $F^\top f$, $F^\top g$
(for $n_F = F^\top f + F^\top g\,\sum_i\rho_iA_i(\ell_i - s)_+$) and $F^\top l$ (the tip
condition). For a world-fixed vector $v$, $(F^\top v)' = -\Omega\times F^\top v$, so each
*given* load is carried as its three components in $F$'s axes instead of the nine of $F$
(and their tangents, five per component with loads): the Newton pass is that much
smaller. $F$ itself is integrated only for the backbone and the tip pose.

**Energy.** The elastic energy density is
$\sum_i \tfrac12 E_iI_i\big[(u_{ix}-\kappa_i)^2 + u_{iy}^2\big] + \tfrac12 m_i^2/(G_iJ_i)$;
the work of the forces accumulates as $\int n\cdot p'\,ds = \int n_{F,z}\,ds =
f\cdot p(\ell_1) + \sum_i\int_0^{\ell_i} q_i\cdot p\,ds$ (integration by parts).

**Layout.** Per-tube quantities are `(n,)` arrays (under `vmap` over the lanes of the batched
engine, `(lanes, n)`). The field integrates $\cos\psi_i$ and $\sin\psi_i$ directly, so it has
no transcendental functions.
"""

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Array, Float, Scalar, TubeVector
from ._loads import Loads, combined_force, hanging_mass
from ._robot import Robot, tip_arc_lengths


class SectionData(eqx.Module):
    r"""What is fixed on one section of the backbone: its ends, which tubes are present
    (1.0 or 0.0), each tube's precurvature at the section's middle (used by
    piecewise-constant shapes), and a bound on each tube's curvature there, 1/m, for the
    per-section step rule (see `_shooting.stacked_sections`)."""

    lower: Scalar
    upper: Scalar
    present: TubeVector
    kappa: TubeVector
    tau: TubeVector
    rate: TubeVector


class State(eqx.Module):
    r"""The state along the backbone. Optional parts are `None` when not integrated.

    - `cos`, `sin`: $\cos\psi_i$, $\sin\psi_i$ per tube. `torque`: $m_i$, N m.
    - `moment`: $(\mu_x, \mu_y)$, the bending part of the internal moment in $F$'s axes,
      N m (loaded problems only).
    - `force`, `gravity`, `tip_moment`: $F^\top f$ (N), $F^\top g$ (m/s^2), $F^\top l$
      (N m), the given loads in $F$'s axes (loaded problems; `None` for a load not given).
    - `frame`: $F$, `(3, 3)` (tip pose and backbones).
    - `turn`: identically zero; its *tangent* is the frame's, as a rotation vector $\theta$
      with $F^\top\delta F = \hat\theta$ (three numbers per tangent instead of nine; the
      stability test's boundary form reads it).
    - `position`: $p$, m. `twist`: $\psi_i$, rad. `energy`: elastic energy so far, J.
      `work`: $\int n\cdot p'\,ds$ so far, J (loaded problems with energy).
    """

    cos: TubeVector
    sin: TubeVector
    torque: TubeVector
    moment: Float[Array, " 2"] | None = None
    force: Float[Array, " 3"] | None = None
    gravity: Float[Array, " 3"] | None = None
    tip_moment: Float[Array, " 3"] | None = None
    frame: Float[Array, "3 3"] | None = None
    turn: Float[Array, " 3"] | None = None
    position: Float[Array, " 3"] | None = None
    twist: TubeVector | None = None
    energy: Scalar | None = None
    work: Scalar | None = None


class Field(eqx.Module):
    """The right-hand side $dy/ds$ for one robot at one translation (and load)."""

    robot: Robot
    translation: TubeVector
    loads: Loads | None
    EI: TubeVector
    GJ: TubeVector
    line_mass: TubeVector  # rho_i A_i, kg/m (0 where no density is known)
    tips: TubeVector  # arc length of each tube's tip, m
    # The built-in twist behind s = 0, \int_0^{-beta_i} tau_i (once per field: every pass
    # starts from it, see `_shooting.base_twist`).
    twist_behind: TubeVector

    def __init__(self, robot: Robot, translation, loads: Loads | None = None):
        self.robot = robot
        self.translation = translation
        self.loads = loads
        self.EI = robot.bending_stiffness
        self.GJ = robot.torsional_stiffness
        self.line_mass = jnp.stack([t.line_mass for t in robot.tubes])
        self.tips = tip_arc_lengths(robot, translation)
        dtype = jnp.result_type(translation)
        self.twist_behind = jnp.stack(
            [
                jnp.asarray(tube.precurvature.torsion_integral(-translation[i]), dtype)
                for i, tube in enumerate(robot.tubes)
            ]
        )

    @property
    def n(self) -> int:
        return self.robot.num_tubes

    def scaled(self, scale) -> "Field":
        """The same field with every load multiplied by `scale` (load continuation)."""
        if self.loads is None:
            return self
        return eqx.tree_at(lambda f: f.loads, self, jax.tree.map(lambda v: v * scale, self.loads))

    @property
    def loaded(self) -> bool:
        return self.loads is not None

    def precurvature(self, s, section: SectionData):
        r"""$(\kappa_i, \tau_i)$ of every tube at arc length `s` on `section`."""
        if all(t.precurvature.is_piecewise_constant for t in self.robot.tubes):
            return section.kappa, section.tau
        kappas, taus = [], []
        for i, tube in enumerate(self.robot.tubes):
            if tube.precurvature.is_piecewise_constant:
                kappas.append(section.kappa[i])
                taus.append(section.tau[i])
            else:
                shift = self.translation[i]
                k, t = tube.precurvature.section_value(
                    s - shift, section.lower - shift, section.upper - shift
                )
                kappas.append(jnp.asarray(k, dtype=section.lower.dtype))
                taus.append(jnp.asarray(t, dtype=section.lower.dtype))
        return jnp.stack(kappas), jnp.stack(taus)

    def weights(self, kappa, section: SectionData):
        r"""$w_i = E_iI_i\kappa_i$ over the tubes present, and $W = \sum E_iI_i$ (never 0)."""
        w = section.present * self.EI * kappa
        total = jnp.sum(section.present * self.EI)
        # A zero-length section past the innermost tip has no tube at all.
        total = jnp.where(total > 0, total, jnp.ones_like(total))
        return w, total

    def __call__(self, s, y: State, section: SectionData, rigid: bool = False) -> State:
        r"""$dy/ds$. With `rigid=True` the tubes are torsionally rigid ($GJ \to \infty$),
        which gives the first-order guesses of `_guess`."""
        kappa, tau = self.precurvature(s, section)
        present = section.present
        w, total = self.weights(kappa, section)
        c, sn = unit_pair(y.cos, y.sin)
        mx, my = jnp.sum(w * c), jnp.sum(w * sn)
        if y.moment is not None:
            mx, my = mx + y.moment[0], my + y.moment[1]
        # Products with reciprocals of what is fixed on the section: XLA:CPU fuses a
        # product into each of its readers, but a division read more than once becomes a
        # kernel of its own (one per stage, in a solve that is a few thousand kernels).
        inverse = 1.0 / total
        Mx, My = mx * inverse, my * inverse
        uy = -sn * Mx + c * My
        compliance = 1.0 / self.GJ
        rate = present * (tau if rigid else tau + y.torque * compliance)
        out = dict(cos=-y.sin * rate, sin=y.cos * rate, torque=-w * uy)
        F = y.frame
        if y.moment is not None:
            axial = jnp.sum(y.torque)
            mass = hanging_mass(self.line_mass, self.tips, present, s)
            nF = combined_force(y.force, y.gravity, mass)
            out["moment"] = jnp.stack([-My * axial + nF[1], Mx * axial - nF[0]])
            # (F^T v)' = -Omega x F^T v for each world-fixed load v.
            for name in ("force", "gravity", "tip_moment"):
                v = getattr(y, name)
                if v is not None:
                    out[name] = jnp.stack([-My * v[2], Mx * v[2], My * v[0] - Mx * v[1]])
        if F is not None:
            # F' = F hat(Mx, My, 0), column by column: elementwise, where a matrix product
            # is a `dot` that keeps XLA:CPU from compiling a loop with it as one kernel.
            out["frame"] = jnp.stack(
                [-My * F[:, 2], Mx * F[:, 2], My * F[:, 0] - Mx * F[:, 1]], axis=1
            )
        if y.turn is not None:
            # (F theta^)' = (F hat(Omega))' gives theta' = delta Omega - Omega x theta. A zero
            # primal whose derivative is Omega - stop_gradient(Omega) - Omega x turn has that
            # tangent: the linearised field integrates theta, three numbers per tangent.
            turn = y.turn
            omega = jnp.stack([Mx, My, jnp.zeros_like(Mx)])
            out["turn"] = omega - jax.lax.stop_gradient(omega) - jnp.cross(omega, turn)
        if y.position is not None:
            out["position"] = F[:, 2]
        if y.twist is not None:
            out["twist"] = rate
        if y.energy is not None:
            ux = c * Mx + sn * My
            out["energy"] = jnp.sum(
                present
                * (0.5 * self.EI * ((ux - kappa) ** 2 + uy**2) + 0.5 * y.torque**2 * compliance)
            )
        if y.work is not None:
            out["work"] = nF[2]
        return State(**out)


@jax.custom_jvp
def _rsqrt(x):
    return jax.lax.rsqrt(x)


@_rsqrt.defjvp
def _rsqrt_jvp(primals, tangents):
    # d(x^-1/2) = -x^-3/2 dx / 2 by products of the value: JAX's own rule divides by x,
    # and a division whose result is read twice is a kernel of its own (one per stage).
    (x,), (dx,) = primals, tangents
    r = jax.lax.rsqrt(x)
    return r, -0.5 * (r * r * r) * dx


def unit_pair(cos: TubeVector, sin: TubeVector) -> tuple[TubeVector, TubeVector]:
    r"""$(\cos\psi_i, \sin\psi_i)$ from the integrated pair, normalised: the exact
    solution keeps $\cos^2 + \sin^2 = 1$, a Runge--Kutta step only to its order, and far
    from the root (huge twist rates) the amplitude can run away. The normalised pair
    changes nothing on the exact solution and keeps every Newton iterate finite."""
    norm = _rsqrt(cos**2 + sin**2)
    return cos * norm, sin * norm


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
