r"""What a Python user would write instead: the same equations in NumPy/SciPy.

The two unloaded baselines solve the model of `cannula_jax/_vector_field.py` written from the
README, independently of the package's code: for each tube the twist $\psi_i$ and the
torsional moment $m_i$,

$$\psi_i' = \tau_i + m_i/(G_iJ_i),\qquad m_i' = -E_iI_i\kappa_i\,u_{iy},\qquad
\begin{bmatrix}u_{ix}\\u_{iy}\end{bmatrix} = R_z(-\psi_i)\,
\frac{\sum_j E_jI_j\kappa_j(\cos\psi_j, \sin\psi_j)}{\sum_j E_jI_j},$$

sums over the tubes present at $s$, with $\psi_i(0) = \alpha_i - \beta_i\zeta_i +
\int\tau_i$ over the transmission, $\zeta_i = m_i(0)/G_iJ_i$, free ends $m_i(\ell_i) =
0$, and the backbone $R' = R\hat u_1$, $p' = Re_3$, $R(0) = R_z(\psi_1(0))$.

- `shooting`: `scipy.integrate.solve_ivp` (DOP853) section by section and
  `scipy.optimize.root` (hybr) on the $n$ base twist rates, from the torsionally rigid
  first-order guess.
- `collocation`: `scipy.integrate.solve_bvp` on $(\psi, m, p, R)$ over $[0, \ell]$; a tube
  that has ended is frozen there, so its free-end condition can be imposed at $\ell$.

**Loads** (Rucker, Jones & Webster, IEEE T-RO 2010), written from the physics, again
independently of the package: a world-frame tip force $F$ and moment $M$ on the innermost
tube's tip $\ell_1$ and each tube's weight $q_i = \rho_i A_i g$, $A_i = \tfrac\pi4(OD_i^2 -
ID_i^2)$, where it lies at $s \ge 0$. The internal force is a dead load in closed form and the
total internal moment $m$ (world frame) follows from the balance of the distal part:

$$n(s) = F + \sum_i q_i\,(\ell_i - s)_+,\qquad m' = -p' \times n,\qquad m(\ell_1) = M.$$

Tube $i$'s frame is $R\,R_z(\theta_i)$, $\theta_i = \psi_i - \psi_1$, so $u_{i,xy} =
R_z(\theta_i)^T u_{1,xy}$, and the bending moments of the tubes present add up to $m$:

$$u_{1,xy} = \frac{(R^Tm)_{xy} + \sum_i E_iI_i\kappa_i(\cos\theta_i, \sin\theta_i)}{\sum_i
E_iI_i},\qquad m_i' = -E_iI_i\kappa_i\,u_{iy},\qquad \psi_i' = \tau_i + m_i/(G_iJ_i),$$

(no friction: contact between the tubes carries no axial moment), $R' = R\hat u_1$ with $u_1 =
(u_{1x}, u_{1y}, \psi_1')$, $p' = Re_3$. Along any solution $e_3 \cdot R^Tm = \sum_i m_i$
(the axial balance), which `shooting_loaded` checks. At $s = 0$: $p = 0$, $R = R_z(\psi_1(0))$,
$\psi_i(0)$ and $m_i(0) = G_iJ_i\zeta_i$ as above, $R(0)^Tm(0) = (b_x, b_y, \sum_i m_i(0))$.

- `shooting_loaded`: the state $(\psi, m_i, p, R, m)$ plus the energy $\int \sum_i
  \tfrac12 E_iI_i|u_{i,xy} - (\kappa_i, 0)|^2 + \tfrac12 m_i^2/G_iJ_i$ (plus the
  transmissions $\tfrac12 G_iJ_i\zeta_i^2(-\beta_i)$), by solve_ivp (DOP853) section by
  section; `root` (hybr) finds the $n + 2$ unknowns $(\zeta, b_x, b_y)$ from the $n + 2$ tip
  conditions $(R^T(m - M))_{xy} = 0$ at $\ell_1$, $m_1(\ell_1) = e_3 \cdot R^TM$, $m_i(\ell_i)
  = 0$ ($i \ge 2$), starting from the unloaded, torsionally rigid robot with the load moment
  $m(0) = M + \int_0^{\ell_1} p' \times n$ accumulated along it. With zero load it is
  `shooting` ($m \equiv 0$).
- `planar_elastica_cantilever`: the planar large-deflection elastica of one straight
  cantilever under a dead tip force, by solve_bvp: an independent check of the above.
"""

import numpy as np
import scipy.integrate
import scipy.optimize


class Model:
    """NumPy description of a robot at one translation (piecewise-constant precurvature)."""

    def __init__(self, robot, translation):
        self.n = robot.num_tubes
        self.EI = np.array([float(t.bending_stiffness) for t in robot.tubes])
        self.GJ = np.array([float(t.torsional_stiffness) for t in robot.tubes])
        self.beta = np.asarray(translation, float)
        self.lengths = np.array([float(t.length) for t in robot.tubes])
        self.tips = self.beta + self.lengths
        self.end = self.tips[0]
        self.pieces = []
        for t in robot.tubes:
            p = t.precurvature
            if not p.is_piecewise_constant:
                raise ValueError("the SciPy baselines support piecewise-constant precurvature")
            self.pieces.append(
                (
                    np.asarray(p.starts, float),
                    np.asarray(p.curvatures, float),
                    np.asarray(p.torsions, float),
                )
            )
        cuts = [0.0, *self.tips]
        for i, (starts, _, _) in enumerate(self.pieces):
            cuts += list(self.beta[i] + starts)
        cuts = np.unique(np.clip(cuts, 0.0, self.end))
        self.cuts = cuts

    def precurvature(self, s):
        """(present, kappa, tau) of every tube at arc length s (a section's interior)."""
        present = s < self.tips
        kappa = np.zeros(self.n)
        tau = np.zeros(self.n)
        for i, (starts, curvatures, torsions) in enumerate(self.pieces):
            sigma = s - self.beta[i]
            k = np.searchsorted(starts, sigma, side="right") - 1
            if k >= 0:
                kappa[i], tau[i] = curvatures[k], torsions[k]
        return present, kappa, tau

    def builtin_twist(self):
        out = np.zeros(self.n)
        for i, (starts, _, torsions) in enumerate(self.pieces):
            ends = np.append(starts[1:], np.inf)
            out[i] = np.sum(torsions * np.clip(np.minimum(-self.beta[i], ends) - starts, 0, None))
        return out

    def psi0(self, alpha, zeta):
        return alpha - self.beta * zeta + self.builtin_twist()

    def rates(self, psi, m, present, kappa, tau, rigid=False):
        EI = self.EI * present
        total = EI.sum()
        mx = np.sum(EI * kappa * np.cos(psi)) / total
        my = np.sum(EI * kappa * np.sin(psi)) / total
        ux = np.cos(psi) * mx + np.sin(psi) * my
        uy = -np.sin(psi) * mx + np.cos(psi) * my
        dpsi = present * (tau if rigid else tau + m / self.GJ)
        dm = -EI * kappa * uy
        return dpsi, dm, ux, uy

    def full_rhs(self, s, y, present, kappa, tau):
        n = self.n
        psi, m = y[:n], y[n : 2 * n]
        R = y[2 * n + 3 :].reshape(3, 3)
        dpsi, dm, ux, uy = self.rates(psi, m, present, kappa, tau)
        u = np.array([ux[0], uy[0], tau[0] + m[0] / self.GJ[0]])
        hat = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
        return np.concatenate([dpsi, dm, R[:, 2], (R @ hat).ravel()])


def _rz(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _integrate(model, y0, rhs, tol):
    y = y0
    for lo, up in zip(model.cuts[:-1], model.cuts[1:]):
        if up - lo <= 0:
            continue
        present, kappa, tau = model.precurvature(0.5 * (lo + up))
        out = scipy.integrate.solve_ivp(
            lambda s, y: rhs(s, y, present, kappa, tau),
            (lo, up),
            y,
            method="DOP853",
            rtol=tol,
            atol=tol,
        )
        y = out.y[:, -1]
    return y


def shooting(robot, rotation, translation, tol=1e-10):
    """Tip position (3,), base torques (n,) and success, by solve_ivp + root."""
    model = Model(robot, translation)
    n = model.n
    alpha = np.asarray(rotation, float)

    def shoot_rhs(rigid):
        def rhs(s, y, present, kappa, tau):
            dpsi, dm, _, _ = model.rates(y[:n], y[n:], present, kappa, tau, rigid)
            return np.concatenate([dpsi, dm])

        return rhs

    psi = model.psi0(alpha, np.zeros(n))
    end = _integrate(model, np.concatenate([psi, np.zeros(n)]), shoot_rhs(True), tol)
    guess = -end[n:] / model.GJ

    def residual(zeta):
        y0 = np.concatenate([model.psi0(alpha, zeta), model.GJ * zeta])
        return _integrate(model, y0, shoot_rhs(False), tol)[n:] / model.GJ

    root = scipy.optimize.root(residual, guess, method="hybr", tol=1e-12)
    zeta = root.x
    psi0 = model.psi0(alpha, zeta)
    y0 = np.concatenate([psi0, model.GJ * zeta, np.zeros(3), _rz(psi0[0]).ravel()])
    end = _integrate(model, y0, model.full_rhs, tol)
    ok = bool(root.success) and np.max(np.abs(end[n : 2 * n] / model.GJ)) < 1e-6
    return end[2 * n : 2 * n + 3], model.GJ * zeta, ok


def collocation(robot, rotation, translation, tol=1e-8, nodes=41):
    """Tip position (3,), base torques (n,) and success, by solve_bvp.

    The coefficients jump at tube tips and precurvature breakpoints, which collocation does
    not resolve; so, as one does with solve_bvp, every section gets its own copy of the
    state on t in [0, 1], joined by continuity conditions (a multi-point problem written
    as a two-point one).
    """
    model = Model(robot, translation)
    n = model.n
    D = 2 * n + 12
    alpha = np.asarray(rotation, float)
    sections = [
        (lo, up, *model.precurvature(0.5 * (lo + up)))
        for lo, up in zip(model.cuts[:-1], model.cuts[1:])
        if up > lo
    ]
    S = len(sections)
    EI, GJ = model.EI[:, None], model.GJ[:, None]

    def field(y, lo, up, present, kappa, tau):
        psi, m = y[:n], y[n : 2 * n]
        R = y[2 * n + 3 :].reshape(3, 3, -1)
        w = EI * present[:, None]
        mx = np.sum(w * kappa[:, None] * np.cos(psi), 0) / np.sum(w, 0)
        my = np.sum(w * kappa[:, None] * np.sin(psi), 0) / np.sum(w, 0)
        uy = -np.sin(psi) * mx + np.cos(psi) * my
        ux0 = np.cos(psi[0]) * mx + np.sin(psi[0]) * my
        u = np.stack([ux0, uy[0], tau[0] + m[0] / model.GJ[0]])
        zero = np.zeros_like(u[0])
        hat = np.array([[zero, -u[2], u[1]], [u[2], zero, -u[0]], [-u[1], u[0], zero]])
        dR = np.einsum("ikm,kjm->ijm", R, hat).reshape(9, -1)
        dy = np.concatenate(
            [present[:, None] * (tau[:, None] + m / GJ), -w * kappa[:, None] * uy, R[:, 2], dR]
        )
        return (up - lo) * dy

    def rhs(t, y):
        return np.concatenate(
            [field(y[k * D : (k + 1) * D], *sec) for k, sec in enumerate(sections)]
        )

    def bc(ya, yb):
        first, last = ya[:D], yb[(S - 1) * D :]
        zeta = first[n : 2 * n] / model.GJ
        psi0 = model.psi0(alpha, zeta)
        joins = [ya[(k + 1) * D : (k + 2) * D] - yb[k * D : (k + 1) * D] for k in range(S - 1)]
        return np.concatenate(
            [
                first[:n] - psi0,
                first[2 * n : 2 * n + 3],
                first[2 * n + 3 :] - _rz(psi0[0]).ravel(),
                *joins,
                last[n : 2 * n] / model.GJ,
            ]
        )

    # Guess: the straight, untwisted robot.
    t = np.linspace(0.0, 1.0, nodes)
    guess = np.zeros((S * D, t.size))
    for k, (lo, up, *_) in enumerate(sections):
        guess[k * D : k * D + n] = alpha[:, None]
        guess[k * D + 2 * n + 2] = lo + t * (up - lo)
        guess[k * D + 2 * n + 3 : (k + 1) * D] = _rz(alpha[0]).ravel()[:, None]
    out = scipy.integrate.solve_bvp(rhs, bc, t, guess, tol=tol, max_nodes=20000)
    tip = out.sol(1.0)[(S - 1) * D + 2 * n : (S - 1) * D + 2 * n + 3]
    return tip, out.sol(0.0)[n : 2 * n], bool(out.success)


# --- External loads ---------------------------------------------------------------------------


class LoadedModel(Model):
    """`Model` plus the loads: a world-frame tip force and moment and the tubes' weight."""

    def __init__(self, robot, translation, tip_force, tip_moment, gravity, densities):
        super().__init__(robot, translation)
        self.F = np.zeros(3) if tip_force is None else np.asarray(tip_force, float)
        self.M = np.zeros(3) if tip_moment is None else np.asarray(tip_moment, float)
        g = np.zeros(3) if gravity is None else np.asarray(gravity, float)
        if densities is None:
            if np.any(g):
                raise ValueError("gravity needs the tubes' densities (kg/m^3)")
            densities = np.zeros(self.n)
        od = np.array([float(t.outer_diameter) for t in robot.tubes])
        id_ = np.array([float(t.inner_diameter) for t in robot.tubes])
        area = np.pi / 4 * (od**2 - id_**2)
        self.q = np.outer(np.asarray(densities, float) * area, g)  # (n, 3) N/m, world frame
        # Residuals and bending unknowns are scaled to curvatures (1/m), like the twist rates.
        self.EI_scale = self.EI.sum()

    def force(self, s):
        """Internal force n(s), world frame: the tip force plus the weight distal to s (the
        line loads are dead loads, so no integration is needed)."""
        return self.F + np.clip(self.tips - s, 0.0, None) @ self.q

    def loaded_rhs(self, s, y, present, kappa, tau, guess=False):
        """d/ds of y = (psi, m_i, p, R, m, energy).

        With `guess`, the shape is that of the unloaded, torsionally rigid robot (the load
        moment m is only accumulated along it), which gives the first guess of the shooting.
        """
        n = self.n
        psi, mt = y[:n], y[n : 2 * n]
        R = y[2 * n + 3 : 2 * n + 12].reshape(3, 3)
        m = y[2 * n + 12 : 2 * n + 15]
        EI = self.EI * present
        total = EI.sum()
        theta = psi - psi[0]  # tube i's frame is R Rz(theta_i)
        c, sn = np.cos(theta), np.sin(theta)
        bend = np.zeros(2) if guess else R[:, :2].T @ m  # (R^T m)_xy
        # Moment balance of the bundle in the innermost tube's frame:
        # sum_i Rz(theta_i) EI_i (u_i - u*_i)_xy = (R^T m)_xy.
        u1x = (bend[0] + np.sum(EI * kappa * c)) / total
        u1y = (bend[1] + np.sum(EI * kappa * sn)) / total
        uix = c * u1x + sn * u1y  # u_i,xy = Rz(theta_i)^T u_1,xy
        uiy = -sn * u1x + c * u1y
        strain = 0.0 if guess else mt / self.GJ
        dpsi = present * (tau + strain)
        # Contact forces between the tubes are normal (no friction), so they carry no axial
        # moment: each tube's torsion is driven by its own bending only.
        dmt = -EI * kappa * uiy
        u = np.array([u1x, u1y, dpsi[0]])
        hat = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
        dm = -np.cross(R[:, 2], self.force(s))
        denergy = 0.5 * np.sum(EI * ((uix - kappa) ** 2 + uiy**2) + present * mt**2 / self.GJ)
        return np.concatenate([dpsi, dmt, R[:, 2], (R @ hat).ravel(), dm, [denergy]])


def _integrate_sampled(model, y0, rhs, tol, at=None):
    """`_integrate`, also returning the state at the arc lengths `at` (sorted, in [0, l_1])."""
    y = y0
    at = np.zeros(0) if at is None else np.asarray(at, float)
    samples = np.full((at.size, y0.size), np.nan)
    samples[at == 0.0] = y0
    for lo, up in zip(model.cuts[:-1], model.cuts[1:]):
        if up - lo <= 0:
            continue
        present, kappa, tau = model.precurvature(0.5 * (lo + up))
        inside = (at > lo) & (at <= up)
        out = scipy.integrate.solve_ivp(
            lambda s, y: rhs(s, y, present, kappa, tau),
            (lo, up),
            y,
            method="DOP853",
            rtol=tol,
            atol=tol,
            dense_output=bool(inside.any()),
        )
        if inside.any():
            samples[inside] = out.sol(at[inside]).T
        y = out.y[:, -1]
    return y, samples


def shooting_loaded(
    robot,
    rotation,
    translation,
    *,
    tip_force=None,
    tip_moment=None,
    gravity=None,
    densities=None,
    tol=1e-10,
    guess=None,
    at=None,
    load_steps=1,
):
    """The loaded equilibrium by solve_ivp (DOP853, section by section) + root (hybr).

    **Arguments:**

    - `robot`, `rotation` ($\\alpha$, rad), `translation` ($\\beta \\le 0$, m).
    - `tip_force`, `tip_moment`: (3,) N and N m, world frame, on the innermost tube's tip.
    - `gravity`: (3,) m/s^2, world frame; needs `densities`, (n,) kg/m^3.
    - `tol`: rtol = atol of the integration.
    - `guess`: a previous result of this function (warm start), or an (n + 2,) array of the
      unknowns: the base twist rates $\\zeta$ (1/m) then the bending base moment
      $(R(0)^T m(0))_{xy}$ (N m). Default: the unloaded, torsionally rigid robot.
    - `at`: arc lengths in $[0, \\ell_1]$ at which to return the backbone.
    - `load_steps`: solve at loads scaled by $k/K$, $k = 1..K$, each warm-starting the next:
      a large load can otherwise take Newton from the first-order guess to another branch.

    **Returns:** a dict with `tip_position` (3,), `tip_rotation` (3, 3), `base_torque` (n,),
    `base_twist` ($\\psi(0)$, n), `base_moment` ($m(0)$, world frame, 3), `energy` (J),
    `success`, `residual` (max, 1/m) and, with `at`, `backbone` (len(at), 3).
    """
    if load_steps > 1:
        scale = lambda v, k: None if v is None else np.asarray(v, float) * k / load_steps
        for k in range(1, load_steps):
            loads = [scale(v, k) for v in (tip_force, tip_moment, gravity)]
            step = dict(tip_force=loads[0], tip_moment=loads[1], gravity=loads[2])
            guess = shooting_loaded(
                robot, rotation, translation, **step, densities=densities, tol=tol, guess=guess
            )
    model = LoadedModel(robot, translation, tip_force, tip_moment, gravity, densities)
    n = model.n
    alpha = np.asarray(rotation, float)
    iR, im = slice(2 * n + 3, 2 * n + 12), slice(2 * n + 12, 2 * n + 15)
    at_sorted = None if at is None else np.sort(np.asarray(at, float))
    if at_sorted is not None and (at_sorted[0] < 0 or at_sorted[-1] > model.end):
        raise ValueError(f"`at` must lie in [0, {model.end}] (the innermost tube's tip)")

    def initial_state(x):
        zeta = x[:n]
        psi0 = model.psi0(alpha, zeta)
        R0 = _rz(psi0[0])
        # The axial base moment is not an unknown: it is the sum of the tubes' torsion.
        m0 = R0 @ np.array([x[n], x[n + 1], np.sum(model.GJ * zeta)])
        return np.concatenate([psi0, model.GJ * zeta, np.zeros(3), R0.ravel(), m0, [0.0]])

    def residual_of(end):
        R, m = end[iR].reshape(3, 3), end[im]
        mt = end[n : 2 * n].copy()
        body = R.T @ (m - model.M)
        mt[0] -= R[:, 2] @ model.M  # the innermost tube carries the axial tip moment
        return np.concatenate([body[:2] / model.EI_scale, mt / model.GJ])

    def residual(x):
        x = np.concatenate([x[:n], x[n:] * model.EI_scale])
        end = _integrate(model, initial_state(x), model.loaded_rhs, tol)
        return residual_of(end)

    if guess is None:
        rigid = lambda s, y, *sec: model.loaded_rhs(s, y, *sec, guess=True)
        psi0 = model.psi0(alpha, np.zeros(n))
        y0 = np.concatenate([psi0, np.zeros(n + 3), _rz(psi0[0]).ravel(), np.zeros(4)])
        end = _integrate(model, y0, rigid, tol)
        # Integrated from m(0) = 0, m(l_1) = -int p' x n; so m(0) = M + int p' x n.
        base = _rz(psi0[0]).T @ (model.M - end[im])
        zeta = -end[n : 2 * n] / model.GJ
        zeta[0] += base[2] / model.GJ[0]
        x0 = np.concatenate([zeta, base[:2]])
    elif isinstance(guess, dict):
        psi0 = np.asarray(guess["base_twist"], float)
        base = _rz(psi0[0]).T @ np.asarray(guess["base_moment"], float)
        x0 = np.concatenate([np.asarray(guess["base_torque"], float) / model.GJ, base[:2]])
    else:
        x0 = np.asarray(guess, float)
    x0 = np.concatenate([x0[:n], x0[n:] / model.EI_scale])

    root = scipy.optimize.root(residual, x0, method="hybr", tol=1e-12)
    x = np.concatenate([root.x[:n], root.x[n:] * model.EI_scale])
    y0 = initial_state(x)
    end, samples = _integrate_sampled(model, y0, model.loaded_rhs, tol, at_sorted)
    error = np.max(np.abs(residual_of(end)))
    R = end[iR].reshape(3, 3)
    # e3 . R^T m = sum_i m_i holds along the solution (a check of the integration).
    drift = abs(R[:, 2] @ end[im] - end[n : 2 * n].sum()) / model.EI_scale
    zeta = x[:n]
    out = dict(
        tip_position=end[2 * n : 2 * n + 3],
        tip_rotation=R,
        base_torque=model.GJ * zeta,
        base_twist=y0[:n],
        base_moment=y0[im],
        energy=end[-1] + 0.5 * np.sum(model.GJ * zeta**2 * -model.beta),
        # Judged by the residual, not root's flag: hybr says "not making good progress" when
        # the first-order guess is already a root to round-off (a small weight, say).
        success=bool(error < 1e-8 and drift < 1e-8),
        residual=error,
    )
    if at is not None:
        order = np.argsort(np.asarray(at, float), kind="stable")
        backbone = np.empty((order.size, 3))
        backbone[order] = samples[:, 2 * n : 2 * n + 3]
        out["backbone"] = backbone
    return out


def backbone_loaded(robot, rotation, translation, at, **loads):
    """Backbone positions p(s) (len(at), 3) of the loaded equilibrium (`shooting_loaded`)."""
    return shooting_loaded(robot, rotation, translation, at=at, **loads)["backbone"]


def planar_elastica_cantilever(EI, L, F_perp, F_axial=0.0):
    """Tip displacement (dx, dz) of a straight clamped cantilever under a dead tip force.

    The rod is clamped at the origin along +z and the force is (F_perp, F_axial) in the
    (x, z) plane (F_axial > 0 pulls). With $\\theta$ the tangent's angle from z towards x,
    moment balance about y is the large-deflection elastica

    $$EI\\,\\theta'' = -(F_\\perp\\cos\\theta - F_{ax}\\sin\\theta),\\qquad \\theta(0) = 0,\\quad
    \\theta'(L) = 0,$$

    and $(x, z)' = (\\sin\\theta, \\cos\\theta)$. Solved with `scipy.integrate.solve_bvp` in
    $t = s/L$, continued from the unloaded rod in load steps (each step's solution is the
    next one's guess, which keeps collocation on the branch that grows from zero load).
    Returns $(x(L), z(L) - L)$, m.
    """
    a, b = F_perp * L**2 / EI, F_axial * L**2 / EI  # dimensionless loads

    def bc(ya, yb):
        return np.array([ya[0], yb[1], ya[2], ya[3]])

    t = np.linspace(0.0, 1.0, 41)
    y = np.zeros((4, t.size))
    y[3] = t
    steps = int(np.ceil(max(abs(a), abs(b)) / 0.5)) + 1
    for lam in np.linspace(0.0, 1.0, steps + 1)[1:]:

        def rhs(t, y, lam=lam):
            theta, k = y[0], y[1]
            return np.stack(
                [k, -lam * (a * np.cos(theta) - b * np.sin(theta)), np.sin(theta), np.cos(theta)]
            )

        out = scipy.integrate.solve_bvp(rhs, bc, t, y, tol=1e-10, max_nodes=100000)
        if not out.success:
            raise RuntimeError(f"the elastica did not converge: {out.message}")
        t, y = out.x, out.y
    tip = out.sol(1.0)
    return np.array([L * tip[2], L * (tip[3] - 1.0)])
