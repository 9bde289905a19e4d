r"""Integration of the equilibrium ODE section by section.

Each section $[a, b]$ of the backbone (see `_robot.sections`) is mapped to $t \in [0, 1]$,
$s = a + t(b - a)$, so that $dy/dt = (b - a) f(s, y)$. The cut points thus enter the
solution smoothly, and zero-length sections cost nothing in accuracy. Two integrators:

- [`FixedSteps`][]: the Butcher tableau of any explicit diffrax Runge--Kutta solver, a
  fixed number of steps per section. No step-size control, so every configuration of a
  batch does the same work, and both forward- and reverse-mode autodiff go through. This
  is the default.
- [`Adaptive`][]: `diffrax.diffeqsolve` with a PID step-size controller on every section;
  the tight reference of the tests and the accuracy benchmarks.

**One discretisation.** The default step count is a rule evaluated on the robot's numbers,
traced or not (inside `jit`/`grad` over the robot it gives exactly what it gives outside),
so a fit and the forward runs of its result are the same discrete problem: each section
has `points` saved points (6) and `substeps` steps between consecutive ones, with
`points * substeps` $\ge \max(6, \lceil 2.5\,\Theta\rceil)$ and $\Theta$ the largest total
precurvature angle $\int|\kappa_i|\,d\sigma$ of any tube. By default (`per_section`)
each section then takes only the steps its own bending angle needs, at most those
`points * substeps`; the points stay where they are.
"""

import abc
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from ._compile import computed_once, one_kernel
from ._custom_types import PyTree

if TYPE_CHECKING:
    import diffrax


def _diffrax():
    """diffrax, imported where it is first needed (tracing an integration, or checking a
    solver given), not with the package: the `cannula` command's second call never
    traces, and importing diffrax (with optimistix and lineax) costs it about half a
    second."""
    import diffrax

    return diffrax


#: Saved points per section of the default rule, and its largest step count per section.
_POINTS = 6
_MAX_STEPS = 66
#: The per-section rule (`FixedSteps(per_section=True)`, the default): steps per radian of
#: the section's largest bending angle, and the fewest steps on any section.
SECTION_STEPS_PER_RADIAN = 4.0
SECTION_MIN_STEPS = 2


class AbstractIntegrator(eqx.Module):
    """How the ODE is integrated across one section."""

    @abc.abstractmethod
    def integrate_section(
        self,
        field: Callable,
        y0: PyTree,
        lower,
        upper,
        save: bool,
        substeps,
        differentiable: bool,
        observe: Callable | None = None,
        acc: PyTree = None,
        saved: Callable | None = None,
        steps=None,
    ) -> tuple[PyTree, PyTree | None, PyTree]:
        """Integrate `field(s, y)` from `s = lower` to `upper` (in `steps` steps where the
        integrator's `section_steps` gives a count).

        Returns the state at `upper`, if `save` the part `saved(y)` of the states at
        `points_per_section` equally spaced arc lengths after `lower` (the last one being
        `upper`; the whole state if `saved` is None), and `observe(y, acc)` folded over
        the states at those points (`acc` unchanged without `observe`).
        """

    @property
    @abc.abstractmethod
    def points_per_section(self) -> int:
        """How many saved points each section contributes to a solution."""

    def substeps(self, robot):
        """Steps between consecutive saved points (1 unless the integrator says more)."""
        del robot
        return 1

    def section_steps(self, section, substeps, factor=None):
        """Steps across `section` (a traced real number), or `None` for
        `points_per_section * substeps` on every section. `factor`: a traced factor on a
        count (at most 1, so that the loops' static bounds hold), or None."""
        del section, substeps, factor
        return None


def _scaled(field, lower, upper):
    length = upper - lower

    def scaled(t, y):
        dy = field(lower + t * length, y)
        return jtu.tree_map(lambda v: length * v, dy)

    return scaled


def _axpy(y, h, ks, coefficients):
    """$y + h \\sum_j c_j k_j$, skipping zero coefficients (a static fact)."""
    terms = [(float(c), k) for c, k in zip(coefficients, ks) if float(c) != 0.0]
    if not terms:
        return y

    def combine(y_leaf, *k_leaves):
        # lax, not jnp: the same operations, traced without jnp's promotion logic
        # (with six stages these combinations were a seventh of `solve`'s tracing).
        dtype = y_leaf.dtype
        products = [jax.lax.mul(np.asarray(c, dtype), k) for (c, _), k in zip(terms, k_leaves)]
        total = functools.reduce(jax.lax.add, products)
        return jax.lax.add(y_leaf, jax.lax.mul(jnp.asarray(h, dtype), total))

    return jtu.tree_map(combine, y, *[k for _, k in terms])


def _select(condition, a: PyTree, b: PyTree) -> PyTree:
    """`a` where `condition` (a scalar) holds, else `b`, leaf by leaf."""
    return jtu.tree_map(lambda u, v: jnp.where(condition, u, v), a, b)


def _loop(first, last, most: int, body: Callable, carry, masked: bool):
    """`lax.fori_loop(first, last, body, carry)`, or with `masked` a scan of the static
    length `most` (>= `last - first`) whose surplus trips are skipped by a `cond`: the form
    reverse-mode autodiff goes through when the bounds are traced."""
    if not masked:
        return jax.lax.fori_loop(first, last, body, carry)

    def trip(carry, k):
        k = first + k
        return jax.lax.cond(k < last, body, lambda _, carry: carry, k, carry), None

    return jax.lax.scan(trip, carry, jnp.arange(most, dtype=jnp.int32))[0]


def piecewise_angle(prec, length, xp=jnp, torsion: bool = False):
    r"""$\int_0^{L} |\kappa(\sigma)|\,d\sigma$ of a piecewise-constant precurvature on a
    tube of length `length` (with `torsion`, of $|\kappa| + |\tau|$), rad; `xp` as in
    [`total_bending_angle`][]."""
    starts, length = xp.asarray(prec.starts), xp.asarray(length)
    if starts.shape[0] == 0:
        return 0.0 * length
    ends = xp.concatenate([starts[1:], length[None]])
    spans = xp.maximum(ends - starts, 0.0)
    rate = xp.abs(xp.asarray(prec.curvatures))
    if torsion:
        rate = rate + xp.abs(xp.asarray(prec.torsions))
    return xp.sum(rate * spans)


def total_bending_angle(robot, xp=jnp):
    r"""$\Theta = \max_i \int_0^{L_i} |\kappa_i(\sigma)|\,d\sigma$, rad (traced or not).

    `xp` is the array namespace: `numpy` evaluates the piecewise-constant tubes of a
    concrete robot without JAX (each eager JAX operation is compiled at its first use in
    a process: about 0.3 s of the first `solve`'s compile on a 2-core machine)."""
    angles = []
    for tube in robot.tubes:
        prec = tube.precurvature
        if prec.is_piecewise_constant:
            angles.append(piecewise_angle(prec, tube.length, xp))
        else:
            sigma = jnp.linspace(0.0, 1.0, 65) * tube.length
            kappa = jnp.abs(jax.vmap(lambda x: prec(x)[0])(sigma))
            angles.append(xp.asarray(jnp.trapezoid(kappa, sigma)))
    return xp.max(xp.stack(angles))


class FixedSteps(AbstractIntegrator):
    r"""A fixed number of explicit Runge--Kutta steps on every section.

    **Arguments:**

    - `solver`: any explicit diffrax Runge--Kutta solver (`diffrax.AbstractERK`); only its
      Butcher tableau is used. Default `None`: Tsit5's (order 5). (None rather than
      `diffrax.Tsit5()`, so that building the default integrator does not import diffrax:
      about a sixth of a second `cannula solve` that finds its program compiled.)
    - `steps`: steps per section (static), or `None` (default) for the rule: 6 saved points
      per section with $m = \lceil \max(6, \lceil 2.5\,\Theta\rceil) / 6\rceil$ steps
      between consecutive ones ($6m \le 66$ steps per section), $\Theta$ the largest total
      precurvature angle of any tube. The rule is evaluated on the robot's numbers whether
      they are concrete or traced, so `jit`/`grad`/`vmap` over robots see the same
      discretisation as a plain call. It keeps the tip within 1 micrometre of the tight
      reference on 100--250 mm robots (see the README).
    - `per_section`: with the rule, give each section only the steps its own bending needs
      (default True): $\nu_k = \min(6m, \max(2, 4\,\theta_k))$ steps across section
      $k$, where $\theta_k = \ell_k \max_i r_i$ over the tubes present on it (length
      $\ell_k$; $r_i$ is $|\kappa_i| + |\tau_i|$, the largest of five samples for a varying
      shape, plus with loads the curvature they can add and the Jacobi fields' wavenumber
      $\sqrt{N/\sum E_iI_i}$, see `_shooting.stacked_sections`). $\nu_k$ is real:
      $\lceil\nu_k\rceil$ steps, all of length $1/\nu_k$ but a shorter last one, so the
      discretisation moves continuously with the actuation (the translations move the
      cuts) and the tip has no jumps. A straight, unloaded section gets 2 steps. The loops
      are of dynamic length (masked to the cap where reverse-mode autodiff must go
      through); the saved points stay 6 per section (a point between step ends is reached
      by one extra step off the trajectory) and the stability test observes every step's
      end. A tube's whole quarter-circle arc reaches the cap (6 equal steps, as before).
      False gives every section $6m$ steps (the rule before 2026-12-17).
    - `refine`: a factor on every section's step count under the per-section rule (static,
      default 1): with 2, each section gets exactly twice its steps, the step doubling of
      the error estimate (`Solution.error_estimate`). Ignored with `steps` or
      `per_section=False`.
    - `stored_stages`: compute each stage's derivative in a computation of its own, which
      stores it once (a conditional's branch, `_compile.computed_once`), instead of leaving
      XLA:CPU to fuse its producer into every stage that reads it, which recomputes it
      there. The values are the same. It pays when each value is wide: [`solve_batch`][]
      turns it on for its lanes (measured in `benchmarks/README.md`); on a single solve the
      extra kernels cost more than the recomputation (default False). Passes that autodiff
      goes through (`differentiable`) recompute instead.
    """

    solver: "diffrax.AbstractERK | None" = None
    steps: int | None = eqx.field(static=True, default=None)
    stored_stages: bool = eqx.field(static=True, default=False)
    per_section: bool = eqx.field(static=True, default=True)
    refine: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        if self.solver is not None and not isinstance(self.solver, _diffrax().AbstractERK):
            raise ValueError(
                "FixedSteps: `solver` must be an explicit diffrax Runge-Kutta solver such as "
                f"diffrax.Tsit5(); got {type(self.solver).__name__}."
            )
        if self.steps is not None and int(self.steps) < 1:
            raise ValueError(f"FixedSteps: `steps` must be >= 1; got {self.steps}.")
        if int(self.refine) < 1:
            raise ValueError(f"FixedSteps: `refine` must be >= 1; got {self.refine}.")

    @property
    def points_per_section(self) -> int:
        return _POINTS if self.steps is None else self.steps

    @property
    def max_substeps(self) -> int:
        return -(-_MAX_STEPS // _POINTS) if self.steps is None else 1

    def substeps(self, robot, xp=jnp):
        if self.steps is not None:
            return 1
        steps = xp.clip(xp.ceil(2.5 * total_bending_angle(robot, xp)), _POINTS, _MAX_STEPS)
        return xp.ceil(steps / _POINTS).astype(xp.int32)

    def section_steps(self, section, substeps, factor=None):
        if self.steps is not None or not self.per_section:
            return None
        # The section's own bending angle: every tube present, curvature and torsion. A
        # real number of steps (the last one shorter), so the discretisation, and with it
        # the tip, moves continuously with the cuts instead of jumping where a count would.
        length = section.upper - section.lower
        rate = jnp.max(section.present * section.rate)
        cap = self.points_per_section * jnp.asarray(substeps, length.dtype)
        refine = self.refine if factor is None else self.refine * factor
        return refine * jnp.clip(SECTION_STEPS_PER_RADIAN * length * rate, SECTION_MIN_STEPS, cap)

    def integrate_section(
        self,
        field,
        y0,
        lower,
        upper,
        save,
        substeps,
        differentiable,
        observe=None,
        acc=None,
        saved=None,
        steps=None,
    ):
        tableau = (_diffrax().Tsit5 if self.solver is None else self.solver).tableau
        c = np.concatenate([[0.0], np.asarray(tableau.c)])
        b = np.asarray(tableau.b_sol)
        a_lower = [np.asarray(a) for a in tableau.a_lower]
        # The last stage of an FSAL tableau only feeds the next step's first stage and
        # has zero weight in the solution: skip it rather than carry it.
        num_stages = len(b)
        while num_stages > 1 and b[num_stages - 1] == 0.0:
            num_stages -= 1
        # Traced once for the stages' identical shapes, then inlined (the same program):
        # without it every stage traces the field (with the variational equations)
        # again; 0.3 s of the four-tube robot's 1.8 s trace and lowering of `solve`.
        f = jax.jit(_scaled(field, lower, upper), inline=True)
        points = self.points_per_section
        dtype = jnp.result_type(lower)
        keep = (lambda y: y) if saved is None else saved
        # (`computed_once` is not for reverse-mode autodiff: only undifferentiated passes.)
        stored = self.stored_stages and not differentiable

        def step(t, y, h):
            ks = []
            for stage in range(num_stages):
                y_stage = y if stage == 0 else _axpy(y, h, ks, a_lower[stage - 1])
                at = t + c[stage] * h
                ks.append(computed_once(f, at, y_stage) if stored else f(at, y_stage))
            return _axpy(y, h, ks, b[:num_stages])

        if steps is not None:
            return self._section_points(
                step, y0, steps, substeps, save, differentiable, observe, acc, keep, dtype
            )
        h = 1.0 / (points * jnp.asarray(substeps, dtype))

        def interval(carry, j):
            y, acc = carry
            start = j * (h * substeps)
            if isinstance(substeps, int) and substeps == 1:
                y = step(start, y, h)
            else:
                # Known when tracing (a concrete robot), `substeps` gives a loop of static
                # length, which every autodiff mode goes through; traced, it is masked.
                y = _loop(
                    0,
                    substeps,
                    self.max_substeps,
                    lambda k, y: step(start + k * h, y, h),
                    y,
                    differentiable and not isinstance(substeps, int),
                )
            # Observed and saved inside the loop: nothing but what is asked for is stacked.
            if observe is not None:
                acc = observe(y, acc)
            return (y, acc), (keep(y) if save else None)

        (y1, acc), ys = jax.lax.scan(interval, (y0, acc), jnp.arange(points, dtype=dtype))
        return y1, ys, acc

    def _section_points(
        self, step, y0, steps, substeps, save, differentiable, observe, acc, keep, dtype
    ):
        r"""$\nu$ steps across the section, $\nu$ real (traced; at most `points *
        substeps`): $n = \lceil\nu\rceil$ steps, all of length $1/\nu$ but the last,
        $1 - (n - 1)/\nu$. At an integer $\nu$ that is $\nu$ equal steps, and the steps
        change continuously with $\nu$ (a step of zero length appears where $\nu$ passes
        an integer). The state is observed after every step. The saved points are where
        they are without a count, at $t_j = j/P$, each reached from the last step end
        before it by one more step off the trajectory (of zero length where they
        coincide), so saving changes neither the trajectory nor the tip."""
        points = self.points_per_section
        nu = jnp.asarray(steps, dtype)
        n = jnp.ceil(nu).astype(jnp.int32)
        h = 1.0 / nu
        last_h = 1.0 - (n - 1).astype(dtype) * h
        per_point = self.refine * (substeps if isinstance(substeps, int) else self.max_substeps)

        def advance(k, carry):
            y, acc = carry
            y = step(k.astype(dtype) * h, y, jnp.where(k == n - 1, last_h, h))
            return y, (acc if observe is None else observe(y, acc))

        def run(first, last, most, carry):
            return _loop(first, last, most, advance, carry, differentiable)

        if not save:
            y1, acc = run(jnp.zeros((), jnp.int32), n, points * per_point, (y0, acc))
            return y1, None, acc

        def ends_before(t):
            # Step ends at k/nu (k < n) and 1: how many lie at or before t < 1.
            return jnp.minimum(jnp.floor(t * nu).astype(jnp.int32), n - 1)

        def interval(carry, j):
            t = (j + 1).astype(dtype) / points
            last = jnp.where(j + 1 == points, n, ends_before(t))
            reached = jnp.where(last == n, 1.0, last.astype(dtype) * h)
            rest = t - reached

            def trip(k, carry):
                # The steps `first` to `last - 1` along the trajectory, then one more trip
                # off it, from the last step end to the point (of length 0 where they
                # coincide, which leaves the state as it is): one `step` in the program
                # instead of a second copy for the points (measured: 0.4--0.5 s of the
                # four-tube robot's `solve` compile), the same backbone to the last bit.
                # The state before the trip is carried along, so that the new state is
                # read once (by two selects, XLA:CPU computed it twice in a single solve).
                y, acc, _ = carry
                off = k == last
                start = jnp.where(off, reached, k.astype(dtype) * h)
                length = jnp.where(off, rest, jnp.where(k == n - 1, last_h, h))
                new = step(start, y, length)
                if observe is not None:
                    acc = _select(off, acc, observe(new, acc))
                return new, acc, y

            y, acc = carry
            first = ends_before(j.astype(dtype) / points)
            if differentiable:
                # The trip off the trajectory even where it has zero length: its derivative
                # with respect to the cuts (through `rest`) is the field there.
                off = jnp.array(True)
            else:
                # Undifferentiated, a trip of zero length (a point that is a step end, e.g.
                # every point of a section at its cap of steps) is not taken: it would leave
                # the state as it is, at the cost of a step. The point's place in steps,
                # (j + 1) nu / P, is exact where it is a whole number; `rest` can be a
                # rounding error away from zero there.
                place = ((j + 1).astype(dtype) * nu) / points
                off = (rest != 0) & (place != last.astype(dtype))
            point, acc, before = _loop(
                first,
                last + off.astype(last.dtype),
                per_point + 2,
                trip,
                (y, acc, y),
                differentiable,
            )
            # After a trip off the trajectory, it goes on from where that trip started.
            return (_select(off, before, point), acc), keep(point)

        (y1, acc), ys = jax.lax.scan(interval, (y0, acc), jnp.arange(points, dtype=jnp.int32))
        return y1, ys, acc


class Adaptive(AbstractIntegrator):
    r"""`diffrax.diffeqsolve` with error control on every section.

    **Arguments:**

    - `solver`: a diffrax solver (default `None`: `diffrax.Dopri8()`).
    - `rtol`, `atol`: tolerances of the PID controller (on the section mapped to
      $[0, 1]$).
    - `max_steps`: step budget per section.
    - `points`: saved points per section in a solution.

    Forward-mode autodiff (used by Newton's method) goes through (`adjoint`, default
    `None`: `diffrax.ForwardMode()`); reverse mode needs
    `adjoint=diffrax.DirectAdjoint()` and is slow. Prefer [`FixedSteps`][] except for
    reference solutions.
    """

    solver: "diffrax.AbstractSolver | None" = None
    rtol: float = 1e-12
    atol: float = 1e-12
    max_steps: int = eqx.field(static=True, default=4096)
    points: int = eqx.field(static=True, default=8)
    adjoint: "diffrax.AbstractAdjoint | None" = None

    @property
    def points_per_section(self) -> int:
        return self.points

    def integrate_section(
        self,
        field,
        y0,
        lower,
        upper,
        save,
        substeps,
        differentiable,
        observe=None,
        acc=None,
        saved=None,
        steps=None,
    ):
        del substeps, differentiable, steps
        diffrax = _diffrax()
        f = _scaled(field, lower, upper)
        dtype = jnp.result_type(lower)
        at_points = save or observe is not None
        saveat = diffrax.SaveAt(
            t1=not at_points,
            ts=jnp.linspace(0.0, 1.0, self.points + 1, dtype=dtype)[1:] if at_points else None,
        )
        solution = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: f(t, y)),
            diffrax.Dopri8() if self.solver is None else self.solver,
            t0=jnp.zeros((), dtype),
            t1=jnp.ones((), dtype),
            dt0=jnp.asarray(0.05, dtype),
            y0=y0,
            saveat=saveat,
            stepsize_controller=diffrax.PIDController(rtol=self.rtol, atol=self.atol),
            max_steps=self.max_steps,
            adjoint=diffrax.ForwardMode() if self.adjoint is None else self.adjoint,
            throw=False,
        )
        ys = solution.ys
        y1 = jtu.tree_map(lambda v: v[-1], ys)
        if observe is not None:
            acc = jax.lax.fori_loop(
                0, self.points, lambda k, acc: observe(jtu.tree_map(lambda v: v[k], ys), acc), acc
            )
        if not save:
            return y1, None, acc
        return y1, (ys if saved is None else saved(ys)), acc


def integrate(
    integrator: AbstractIntegrator,
    field: Callable,
    y0: PyTree,
    sections: PyTree,
    *,
    substeps=1,
    save: bool = False,
    saved: Callable | None = None,
    observe: Callable | None = None,
    acc0: PyTree = None,
    active=None,
    differentiable: bool = True,
    factor=None,
) -> tuple[PyTree, PyTree | None, PyTree]:
    """Integrate `field(s, y, section)` across all sections (stacked along their leading
    axis) with `lax.scan`.

    - `save`: also return the states at every saved point, stacked as
      `(sections * points_per_section, ...)`; `saved(y)` picks the part of a state to keep
      (a selection of leaves, applied to stacked states too; default: all of it).
    - `observe(y, acc)`: folded over the state at every saved point (e.g. the smallest
      focal determinant); returns the final `acc`.
    - `active`: `(sections,)` booleans, not batched, saying which sections to integrate
      (the batched engine passes whether any element of its chunk has the section at
      non-zero length); default: every section of non-zero length.
    - `differentiable`: whether autodiff must go through (inner loops of static length,
      masked). With False the loops are of dynamic length and nothing of zero length is
      evaluated (sections, or trips to a saved point that is a step end), so no derivative
      with respect to the cut points goes through; forward mode goes through the rest.
    - `factor`: a traced factor (at most 1) on the steps of an integrator whose
      `section_steps` gives counts (see there); None: 1.

    Returns `(y1, saved or None, acc)`.
    """
    points = integrator.points_per_section
    fractions = np.arange(1, points + 1) / points
    keep = (lambda y: y) if saved is None else saved
    pack, unpack = _packing(keep, y0) if save else (None, None)

    def body(carry, item):
        y, acc = carry
        section, on = item
        f = lambda s, y: field(s, y, section)  # noqa: E731

        def run(y, acc):
            steps = integrator.section_steps(section, substeps, factor)
            return integrator.integrate_section(
                f,
                y,
                section.lower,
                section.upper,
                save,
                substeps,
                differentiable,
                observe=observe,
                acc=acc,
                saved=saved,
                steps=steps,
            )

        def skip(y, acc):
            # A zero-length section (cut points that coincide, e.g. tubes ending together)
            # leaves the state unchanged. Where derivatives go through, one field
            # evaluation instead of the steps keeps the derivative with respect to the
            # section's length, f(y), which every consistent Runge--Kutta scheme has at
            # zero length. Its points are all its start, already observed (the end of the
            # section before, or s = 0, where `acc0` is the observation), so `observe`
            # is not applied.
            if not differentiable:
                # Nothing to evaluate where no derivative is taken: every point is the start.
                ys = None
                if save:
                    ys = jtu.tree_map(lambda v: jnp.broadcast_to(v, (points,) + v.shape), keep(y))
                return y, ys, acc
            length = section.upper - section.lower
            dy = f(section.lower, y)
            y1 = jtu.tree_map(lambda v, d: v + length * d, y, dy)
            if not save:
                return y1, None, acc
            ys = jtu.tree_map(
                lambda v, d: (
                    v[None]
                    + (length * fractions.astype(v.dtype)).reshape((points,) + (1,) * v.ndim)
                    * d[None]
                ),
                keep(y),
                keep(dy),
            )
            return y1, ys, acc

        if on is None:
            on = section.upper > section.lower
        # Outside vmap (or with an unbatched `on`) this is a real branch; under vmap with a
        # batched `on` it becomes a select (both run).
        y1, ys, acc = jax.lax.cond(on, run, skip, y, acc)
        return (y1, acc), (pack(ys) if save else None)

    def sweep(carry, items):
        return jax.lax.scan(body, carry, items)

    if differentiable:
        (y1, acc), ys = sweep((y0, acc0), (sections, active))
    else:
        # Undifferentiated passes (the search's Newton passes, the closing pass, the error
        # estimate): the whole sweep over the sections as one kernel (see
        # `_compile.one_kernel`; under `vmap` it is the sweep itself).
        (y1, acc), ys = one_kernel(sweep, (y0, acc0), (sections, active))
    if save:
        ys = unpack(ys.reshape(-1, ys.shape[-1]))
    return y1, ys, acc


def _packing(keep: Callable, y0: PyTree) -> tuple[Callable, Callable]:
    """Pack a section's saved points (the leaves of `keep(y)`, stacked over the points)
    into one `(points, size)` array, and unpack the `(..., size)` result.

    Why: XLA:CPU runs the thunks of a loop body as a dataflow graph on its thread pool
    unless every buffer in it has at most 512 bytes (then in order, on one thread). The
    section loop writes its points into the whole backbone's buffers, which are larger:
    one write there instead of one per leaf leaves that body next to nothing to hand to
    another thread (on this project's 2-core VM a hand-off costs microseconds). The step
    loops inside a section keep a buffer per leaf (`points` rows each, small)."""
    leaves, structure = jtu.tree_flatten(jax.eval_shape(keep, y0))
    shapes = [leaf.shape for leaf in leaves]
    cuts = np.cumsum([int(np.prod(shape)) for shape in shapes])[:-1]

    def pack(ys):
        parts = jtu.tree_leaves(ys)
        return jnp.concatenate([v.reshape(v.shape[0], -1) for v in parts], axis=-1)

    def unpack(flat):
        parts = jnp.split(flat, cuts, axis=-1)
        lead = flat.shape[:-1]
        return jtu.tree_unflatten(structure, [v.reshape(lead + s) for v, s in zip(parts, shapes)])

    return pack, unpack


#: `static_substeps` of the robots seen lately, by the robot's numbers (evaluating the rule
#: eagerly costs about a millisecond of JAX dispatch, more than a warm solve).
_MEMO: dict = {}
_MEMO_SIZE = 64
#: The same per robot object (`_robot.per_robot`): reading the numbers back to build
#: `_MEMO`'s key took 60 of a warm `solve`'s 90 microseconds in Python (paper robot).
_BY_ROBOT: dict = {}


def static_substeps(integrator: AbstractIntegrator, robot) -> int | None:
    """`integrator.substeps(robot)` as a Python int when the robot's numbers are concrete
    (so the compiled loops have static lengths), else `None` (the rule is then evaluated on
    the traced robot inside the computation: the same number either way)."""
    from ._robot import per_robot

    return per_robot(_BY_ROBOT, robot, integrator, lambda: _by_numbers(integrator, robot))


def _by_numbers(integrator, robot) -> int | None:
    leaves, structure = jtu.tree_flatten(robot)
    key = None
    if not any(isinstance(v, jax.core.Tracer) for v in leaves):
        arrays = [np.asarray(v) for v in leaves]
        key = (integrator, structure, tuple((a.dtype.str, a.shape, a.tobytes()) for a in arrays))
        try:
            return _MEMO[key]
        except (KeyError, TypeError):  # TypeError: an unhashable integrator
            pass
    value = _evaluate_rule(integrator, robot, key is not None)
    if key is not None and value is not None:
        try:
            if len(_MEMO) >= _MEMO_SIZE:
                _MEMO.pop(next(iter(_MEMO)))
            _MEMO[key] = value
        except TypeError:  # an unhashable integrator
            pass
    return value


def _evaluate_rule(integrator, robot, concrete: bool) -> int | None:
    # Inside a user's `jit` the robot closed over is concrete, but jnp operations on it
    # would be staged out: evaluate the rule eagerly where its inputs allow.
    if concrete and isinstance(integrator, FixedSteps):
        value = integrator.substeps(robot, xp=np)
    else:
        with jax.ensure_compile_time_eval():
            value = integrator.substeps(robot)
    try:
        return value if isinstance(value, int) else int(value)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerIntegerConversionError):
        return None
