r"""Integration of the equilibrium ODE section by section.

Each section $[a, b]$ of the backbone (see [`cannula_jax.Robot`][] and `Sections`) is
mapped to $t \in [0, 1]$, $s = a + t(b - a)$, so that $dy/dt = (b - a) f(s, y)$. The cut
points thus enter the solution smoothly, and zero-length sections cost nothing in
accuracy. Two integrators are offered:

- [`FixedSteps`][]: the Butcher tableau of any explicit diffrax Runge--Kutta solver,
  stepped a fixed number of times per section inside `lax.scan`. No step-size control,
  so the cost is known in advance, every configuration of a `vmap` batch does the same
  work, and both forward- and reverse-mode autodiff go through. This is the default.
- [`Adaptive`][]: `diffrax.diffeqsolve` with a PID step-size controller on every
  section; used as the tight reference in the tests and the accuracy benchmarks.
"""

import abc
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from ._custom_types import PyTree


class AbstractIntegrator(eqx.Module):
    """How the ODE is integrated across one section."""

    @abc.abstractmethod
    def integrate_section(
        self, field: Callable, y0: PyTree, args: PyTree, lower, upper, save: bool
    ) -> tuple[PyTree, PyTree | None]:
        """Integrate `field` from `s = lower` to `upper`.

        Returns the state at `upper` and, if `save`, the states at `points_per_section`
        equally spaced arc lengths after `lower` (the last one being `upper`).
        """

    @property
    @abc.abstractmethod
    def points_per_section(self) -> int:
        """How many saved points each section contributes to a solution."""


def _scaled(field, lower, upper):
    length = upper - lower

    def scaled(t, y, args):
        dy = field(lower + t * length, y, args)
        return jtu.tree_map(lambda v: length * v, dy)

    return scaled


def _axpy(y, h, ks, coefficients):
    """$y + h \\sum_j c_j k_j$, skipping zero coefficients (a static fact)."""
    terms = [(float(c), k) for c, k in zip(coefficients, ks) if float(c) != 0.0]
    if not terms:
        return y

    def combine(y_leaf, *k_leaves):
        total = sum(c * k for (c, _), k in zip(terms, k_leaves))
        return y_leaf + h * total

    return jtu.tree_map(combine, y, *[k for _, k in terms])


class FixedSteps(AbstractIntegrator):
    r"""A fixed number of explicit Runge--Kutta steps on every section.

    **Arguments:**

    - `solver`: any explicit diffrax Runge--Kutta solver (`diffrax.AbstractERK`); only its
      Butcher tableau is used. Default `diffrax.Tsit5()` (order 5).
    - `steps`: steps per section (static), or `None` (default) to choose from the robot
      when it is solved: $\max(6, \lceil 2.5\,\Theta \rceil)$ with $\Theta$ the largest
      total precurvature angle $\int|\kappa_i|\,d\sigma$ of any tube (12 when the robot is
      traced, e.g. under `vmap` over robots). This keeps the tip within 1 micrometre of the
      tight reference on 100--250 mm robots (see the README).
    """

    solver: diffrax.AbstractERK = diffrax.Tsit5()
    steps: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if not isinstance(self.solver, diffrax.AbstractERK):
            raise ValueError(
                "FixedSteps: `solver` must be an explicit diffrax Runge-Kutta solver such as "
                f"diffrax.Tsit5(); got {type(self.solver).__name__}."
            )
        if self.steps is not None and int(self.steps) < 1:
            raise ValueError(f"FixedSteps: `steps` must be >= 1; got {self.steps}.")

    @property
    def points_per_section(self) -> int:
        if self.steps is None:
            raise ValueError("FixedSteps(steps=None) must be resolved for a robot first.")
        return self.steps

    def for_robot(self, robot) -> "FixedSteps":
        """This integrator with `steps` chosen for `robot` if it was left as `None`."""
        if self.steps is not None:
            return self
        return FixedSteps(solver=self.solver, steps=default_steps(robot))

    def integrate_section(self, field, y0, args, lower, upper, save):
        tableau = self.solver.tableau
        c = np.concatenate([[0.0], np.asarray(tableau.c)])
        b = np.asarray(tableau.b_sol)
        a_lower = [np.asarray(a) for a in tableau.a_lower]
        # The last stage of an FSAL tableau only feeds the next step's first stage and
        # has zero weight in the solution: skip it rather than carry it.
        num_stages = len(b)
        while num_stages > 1 and b[num_stages - 1] == 0.0:
            num_stages -= 1
        f = _scaled(field, lower, upper)
        h = 1.0 / self.steps

        def step(y, k):
            t = k * h
            ks = []
            for stage in range(num_stages):
                y_stage = y if stage == 0 else _axpy(y, h, ks, a_lower[stage - 1])
                ks.append(f(t + c[stage] * h, y_stage, args))
            y_next = _axpy(y, h, ks, b[:num_stages])
            return y_next, (y_next if save else None)

        dtype = jnp.result_type(lower)
        return jax.lax.scan(step, y0, jnp.arange(self.steps, dtype=dtype))


class Adaptive(AbstractIntegrator):
    r"""`diffrax.diffeqsolve` with error control on every section.

    **Arguments:**

    - `solver`: a diffrax solver (default `diffrax.Dopri8()`).
    - `rtol`, `atol`: tolerances of the PID controller (on the section mapped to
      $[0, 1]$).
    - `max_steps`: step budget per section.
    - `points`: saved points per section in a solution.

    Forward-mode autodiff (used by Newton's method) goes through; reverse mode needs
    `adjoint=diffrax.DirectAdjoint()` and is slow. Prefer [`FixedSteps`][] except for
    reference solutions.
    """

    solver: diffrax.AbstractSolver = diffrax.Dopri8()
    rtol: float = 1e-12
    atol: float = 1e-12
    max_steps: int = eqx.field(static=True, default=4096)
    points: int = eqx.field(static=True, default=8)
    adjoint: diffrax.AbstractAdjoint = diffrax.ForwardMode()

    @property
    def points_per_section(self) -> int:
        return self.points

    def integrate_section(self, field, y0, args, lower, upper, save):
        f = _scaled(field, lower, upper)
        dtype = jnp.result_type(lower)
        saveat = diffrax.SaveAt(
            t1=not save,
            ts=jnp.linspace(0.0, 1.0, self.points + 1, dtype=dtype)[1:] if save else None,
        )
        solution = diffrax.diffeqsolve(
            diffrax.ODETerm(f),
            self.solver,
            t0=jnp.zeros((), dtype),
            t1=jnp.ones((), dtype),
            dt0=jnp.asarray(0.05, dtype),
            y0=y0,
            args=args,
            saveat=saveat,
            stepsize_controller=diffrax.PIDController(rtol=self.rtol, atol=self.atol),
            max_steps=self.max_steps,
            adjoint=self.adjoint,
            throw=False,
        )
        if save:
            ys = solution.ys
            y1 = jtu.tree_map(lambda v: v[-1], ys)
            return y1, ys
        return jtu.tree_map(lambda v: v[-1], solution.ys), None


def default_steps(robot) -> int:
    """Steps per section for `robot`: 2.5 per radian of its most curved tube, at least 6."""
    angles = []
    for tube in robot.tubes:
        prec = tube.precurvature
        try:
            length = float(tube.length)
            if prec.is_piecewise_constant:
                starts = np.asarray(prec.starts, dtype=float)
                ends = np.append(starts[1:], length)
                angles.append(float(np.sum(np.abs(np.asarray(prec.curvatures)) * (ends - starts))))
            else:
                sigma = np.linspace(0.0, length, 65)
                kappa = np.abs(np.asarray(jax.vmap(lambda x: prec(x)[0])(jnp.asarray(sigma))))
                angles.append(float(np.trapezoid(kappa, sigma)))
        except (
            TypeError,
            jax.errors.ConcretizationTypeError,
            jax.errors.TracerArrayConversionError,
        ):
            return 12
    return int(min(64, max(6, np.ceil(2.5 * max(angles)))))


def integrate(
    integrator: AbstractIntegrator,
    field: Callable,
    y0: PyTree,
    sections: PyTree,
    make_args: Callable,
    save: bool,
) -> tuple[PyTree, PyTree | None]:
    """Integrate across all sections (stacked along their leading axis) with `lax.scan`.

    Returns the final state and, if `save`, the saved states stacked as
    `(sections * points_per_section, ...)`.
    """

    points = integrator.points_per_section
    fractions = np.arange(1, points + 1) / points

    def body(y, section):
        args = make_args(section)

        def run(y):
            return integrator.integrate_section(field, y, args, section.lower, section.upper, save)

        def skip(y):
            # A zero-length section (cut points that coincide, e.g. tubes ending together)
            # leaves the state unchanged; one field evaluation instead of the steps keeps
            # the derivative with respect to the section's length, f(y), which every
            # consistent Runge--Kutta scheme has at zero length.
            length = section.upper - section.lower
            dy = field(section.lower, y, args)
            y1 = jtu.tree_map(lambda v, d: v + length * d, y, dy)
            if not save:
                return y1, None
            ys = jtu.tree_map(
                lambda v, d: (
                    v[None]
                    + (length * fractions.astype(v.dtype)).reshape((points,) + (1,) * v.ndim)
                    * d[None]
                ),
                y,
                dy,
            )
            return y1, ys

        # Outside vmap this is a real branch; under vmap it becomes a select (both run).
        return jax.lax.cond(section.upper > section.lower, run, skip, y)

    y1, ys = jax.lax.scan(body, y0, sections)
    if save:
        ys = jtu.tree_map(lambda v: v.reshape((-1,) + v.shape[2:]), ys)
    return y1, ys
