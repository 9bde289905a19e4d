"""What a solve returns, and how it reports failure."""

import equinox as eqx

from ._custom_types import Array, Bool, BoolScalar, Float, IntScalar, Scalar, TubeVector


class RESULTS(eqx.Enumeration):
    """Result codes of [`solve`][] (an `equinox.Enumeration`, as optimistix's are; its own,
    so that importing the package does not import optimistix)."""

    successful = ""
    nonlinear_max_steps_reached = (
        "Newton's method reached `max_steps` from every start without converging. Try a "
        "larger `max_steps` or an `initial_guess` (the solution at a nearby actuation)."
    )

    invalid_actuation = (
        "The actuation breaks a constraint: translations must satisfy "
        "beta_1 <= beta_2 <= ... <= 0, each tube's tip must be at or beyond the next outer "
        "tube's tip, and the outermost tip at or beyond s = 0 (and all inputs finite). "
        "Call cannula_jax.solve outside jit to get the constraint by name."
    )
    residual_too_large = (
        "The shooting residual (tube-end torsional moments) of the returned shape is larger "
        "than the tolerance: the root find stopped without converging."
    )
    invalid_parameters = (
        "A tube parameter is out of range (a non-positive diameter, modulus, length or "
        "density, an inner diameter not below the outer one, a Poisson ratio outside "
        "(-1, 0.5], a precurvature start outside the tube, or a non-finite value): build "
        "the robot outside jit to get the field by name."
    )


class ConvergenceError(RuntimeError):
    """Raised by `solve(..., throw=True)` when no equilibrium was found."""


class UnstableEquilibriumWarning(UserWarning):
    """`solve` returned an equilibrium that is not a local minimum of the energy."""


class Solution(eqx.Module):
    r"""An equilibrium conformation.

    Arc length `s` runs from the constraint point $s = 0$ to the innermost tube's tip.
    Rotations are $3\times3$ matrices whose columns are the body axes (the innermost
    tube's material frame) in world coordinates. If the solve failed
    (`converged == False`), every geometric field is NaN and `result` says why.

    **Attributes:**

    - `s`: `(k,)` arc lengths of the saved points, m (a section end appears twice when
      two cut points coincide).
    - `position`: `(k, 3)` backbone points $p(s)$, m.
    - `rotation`: `(k, 3, 3)` backbone frames $R(s)$.
    - `twist`: `(k, n)` absolute twist angles $\psi_i(s)$ of each tube's material frame,
      rad ($\psi_i' = u_{iz}$). Beyond tube $i$'s tip the value is held at the tip's.
    - `torque`: `(k, n)` torsional moments $m_i(s) = G_iJ_i(u_{iz} - \tau_i)$, N m.
    - `moment`: `(k, 3)` the total internal moment $m(s)$ in world coordinates, N m (the
      moment the distal part exerts on the proximal one; its bending part is zero without
      loads).
    - `present`: `(k, n)` whether tube $i$ is present at `s`.
    - `tip_position`: `(3,)`, m. `tip_rotation`: `(3, 3)`.
    - `base_torque`: `(n,)` $G_iJ_i(u_{iz}(0) - \tau_i(0))$, the torsional moment in
      each tube's straight transmission, N m (what the actuator applies).
    - `base_twist_rate`: `(n,)` $u_{iz}(0) - \tau_i(0)$, 1/m: the shooting unknowns.
      Pass a `Solution` as `initial_guess` to warm-start another solve.
    - `base_force`, `base_moment`: `(3,)` the internal force $n(0)$ and moment $m(0)$ at
      the constraint point, world frame, N and N m (what the actuation unit must react;
      zero force without loads).
    - `energy`: total elastic energy, J (bending and torsion for $s \ge 0$, torsion of
      the transmissions; the constant bending energy of curved parts held straight
      behind $s = 0$ is not included).
    - `work`: the work of the tip force and of gravity, $f\cdot p(\ell_1) +
      \sum_i\int q_i\cdot p\,ds$, J (0 without loads). `potential_energy` =
      `energy - work` is what a stable equilibrium minimises locally (a tip moment has no
      potential and is not included).
    - `residual`: the tip conditions, 1/m: `(n,)` tube-end torsions without loads,
      `(n + 2,)` with loads (the last two: the bending moment at the tip minus the tip
      moment, divided by $\sum E_iI_i$).
    - `converged`: bool. `result`: a [`RESULTS`][] code. `num_steps`: Newton iterations
      (all starts tried, plus the final polish; see `branch` in [`solve`][]; the first
      start's coarse polish in `_guess` is not counted).
    - `stable`: bool, whether the equilibrium is a strict local minimum of the energy
      (the conjugate-point test of `_stability`; False if not converged).
    - `stability_margin`: $\min_\ell \det\partial c(\ell)/\partial x$, positive iff
      stable, 1 for a straight robot, 0 where equilibria fold; differentiable. Where that
      is positive but the boundary form at the root is not positive definite (an even
      number of focal points at once, see `_stability`), the form's smallest scaled pivot,
      in $[-1, 0)$. Without loads it is read at the last Newton iterate, within $10^4$
      Newton tolerances of the root (about $10^{-6}$ relative; its derivatives are those at
      the root), so that the closing pass needs no tangents.
    - `multistable`: bool, whether the branch choice saw another stable equilibrium at this
      actuation (so the robot may rest on either; see `branch` in [`solve`][]).
    - `error_estimate`: the tip's discretisation error, m, estimated by step doubling at
      the root (NaN with [`Adaptive`][], whose own tolerances govern it).
    """

    s: Float[Array, " points"]
    position: Float[Array, "points 3"]
    rotation: Float[Array, "points 3 3"]
    twist: Float[Array, "points tubes"]
    torque: Float[Array, "points tubes"]
    moment: Float[Array, "points 3"]
    present: Bool[Array, "points tubes"]
    base_torque: TubeVector
    base_twist_rate: TubeVector
    base_force: Float[Array, " 3"]
    base_moment: Float[Array, " 3"]
    energy: Scalar
    work: Scalar
    residual: Float[Array, " conditions"]
    converged: BoolScalar
    result: RESULTS
    num_steps: IntScalar
    stable: BoolScalar
    stability_margin: Scalar
    multistable: BoolScalar
    error_estimate: Scalar

    @property
    def tip_position(self) -> Float[Array, "*batch 3"]:
        return self.position[..., -1, :]

    @property
    def tip_rotation(self) -> Float[Array, "*batch 3 3"]:
        return self.rotation[..., -1, :, :]

    @property
    def base_twist(self) -> Float[Array, "*batch tubes"]:
        r"""$\psi_i(0)$, the twist angle of each tube at the constraint point, rad."""
        return self.twist[..., 0, :]

    @property
    def potential_energy(self) -> Float[Array, "*batch"]:
        """Elastic energy minus the work of the tip force and gravity, J."""
        return self.energy - self.work

    @property
    def message(self) -> str:
        """The result as text (for an unbatched solution)."""
        return RESULTS[self.result]
