r"""Precurvature of a tube: its stress-free shape as a function of its own arc length.

A tube's undeformed centreline is described in its Frenet--Serret frame, with the
convention of the paper (footnote 1 of Rucker & Webster 2009): body $e_3$ is the tangent,
the Frenet normal is $-e_2$ and the binormal $e_1$, so the precurvature vector is

$$u_i^*(\sigma) = \kappa_i(\sigma)\, e_1 + \tau_i(\sigma)\, e_3,$$

with $\sigma$ the arc length measured from the tube's *base*. A positive curvature bends
the tube towards $-y$ of its own frame.

Two families are provided:

- piecewise-constant shapes ([`Straight`][], [`Arc`][], [`Helix`][], [`Piecewise`][]),
  whose sections are integrated exactly between their breakpoints;
- [`AbstractSmoothPrecurvature`][], to be subclassed by users with any differentiable
  function of arc length (with optional breakpoints where it may jump).
"""

import abc
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Float, Scalar

# Gauss-Legendre nodes/weights on [0, 1] used for the torsion integral of smooth
# precurvatures over a held-straight transmission (8 nodes: exact for degree 15).
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


class AbstractPrecurvature(eqx.Module):
    r"""Abstract base class of all precurvatures.

    A precurvature maps the tube's own arc length $\sigma$ (from its base, in m) to its
    Frenet--Serret curvature $\kappa$ (1/m, about body $e_1$) and torsion $\tau$ (1/m, about
    body $e_3$). It is piecewise smooth: `breakpoints()` lists, in increasing order, the
    arc lengths at which $\kappa$ or $\tau$ may jump. The solver puts an integration
    boundary at each of them, so the jumps are resolved exactly.
    """

    @abc.abstractmethod
    def __call__(self, sigma: ArrayLike) -> tuple[Scalar, Scalar]:
        """Return `(kappa, tau)` at arc length `sigma` from the tube's base."""

    @abc.abstractmethod
    def breakpoints(self) -> Float[Array, " breakpoints"]:
        """Arc lengths (from the base) where the precurvature may be discontinuous."""

    @abc.abstractmethod
    def section_value(
        self, sigma: ArrayLike, lower: ArrayLike, upper: ArrayLike
    ) -> tuple[Scalar, Scalar]:
        r"""`(kappa, tau)` at `sigma` for the smooth piece that covers `(lower, upper)`.

        The solver integrates between consecutive breakpoints, and its Runge--Kutta
        stages evaluate the precurvature at the ends of a section, where a jump makes the
        value ambiguous. This method resolves that: it returns the one-sided value of the
        piece that contains the open interval `(lower, upper)`.
        """

    @abc.abstractmethod
    def torsion_integral(self, sigma: ArrayLike) -> Scalar:
        r"""$\int_0^\sigma \tau(s)\,ds$: the built-in twist of the first `sigma` metres."""

    @property
    @abc.abstractmethod
    def is_piecewise_constant(self) -> bool:
        """Whether `(kappa, tau)` is constant between breakpoints (a static fact)."""


def _as_float_array(value, name: str) -> Array | np.ndarray:
    """`value` as a floating-point array of a strong dtype: NumPy where it is concrete (so
    that building a robot runs no JAX operation: each eager one is a program of its own to
    trace and compile or fetch from the cache, about 10 ms each on every command-line
    call), JAX where it is traced. [`_leaf`][] makes the leaf stored."""
    if not isinstance(value, jax.core.Tracer):
        host = np.asarray(value)
        if np.issubdtype(host.dtype, np.floating):
            return host
        return host.astype(jnp.result_type(float))
    array = jnp.asarray(value)
    # A strong dtype: a Python float would give a weakly typed leaf, and robots built from
    # floats and from arrays would then compile separately.
    dtype = array.dtype if jnp.issubdtype(array.dtype, jnp.floating) else jnp.result_type(float)
    array = jnp.asarray(array, dtype=dtype)
    return array


def _leaf(value) -> Array:
    """A module's array leaf from [`_as_float_array`][]'s value: a NumPy array is put on
    the default device (a transfer, no program compiled), in JAX's dtype for it."""
    return jax.device_put(value) if isinstance(value, np.ndarray) else value


def _zeros_like(value):
    return np.zeros_like(value) if isinstance(value, np.ndarray) else jnp.zeros_like(value)


class _AbstractPiecewiseConstant(AbstractPrecurvature):
    r"""Precurvature that is constant between its breakpoints.

    Straight up to `starts[0]`, then $(\kappa_k, \tau_k)$ on $[\,\text{starts}_k,
    \text{starts}_{k+1})$, the last section extending to the tube's end.
    """

    starts: eqx.AbstractVar[Float[Array, " sections"]]
    curvatures: eqx.AbstractVar[Float[Array, " sections"]]
    torsions: eqx.AbstractVar[Float[Array, " sections"]]

    def __call__(self, sigma: ArrayLike) -> tuple[Scalar, Scalar]:
        sigma = jnp.asarray(sigma)
        if self.starts.shape[0] == 0:
            zero = jnp.zeros_like(sigma, dtype=jnp.result_type(sigma, float))
            return zero, zero
        # index of the last section whose start is <= sigma; -1 before the first one
        index = jnp.sum(sigma >= self.starts) - 1
        inside = index >= 0
        index = jnp.maximum(index, 0)
        kappa = jnp.where(inside, self.curvatures[index], 0.0)
        tau = jnp.where(inside, self.torsions[index], 0.0)
        return kappa, tau

    def breakpoints(self) -> Float[Array, " breakpoints"]:
        return self.starts

    def section_value(self, sigma, lower, upper) -> tuple[Scalar, Scalar]:
        # Constant on the section, so its midpoint (never a breakpoint) decides.
        del sigma
        return self(0.5 * (jnp.asarray(lower) + jnp.asarray(upper)))

    def torsion_integral(self, sigma: ArrayLike) -> Scalar:
        sigma = jnp.asarray(sigma)
        if self.starts.shape[0] == 0:
            return jnp.zeros_like(sigma, dtype=jnp.result_type(sigma, float))
        ends = jnp.concatenate([self.starts[1:], jnp.array([jnp.inf])])
        covered = jnp.clip(jnp.minimum(sigma, ends) - self.starts, min=0.0)
        return jnp.sum(self.torsions * covered)

    @property
    def is_piecewise_constant(self) -> bool:
        return True


class Straight(_AbstractPiecewiseConstant):
    """A straight tube: zero curvature and torsion everywhere."""

    starts: Float[Array, " 0"]
    curvatures: Float[Array, " 0"]
    torsions: Float[Array, " 0"]

    def __init__(self):
        empty = _leaf(np.zeros((0,), dtype=jnp.result_type(float)))
        self.starts = empty
        self.curvatures = empty
        self.torsions = empty


class Arc(_AbstractPiecewiseConstant):
    r"""Straight for `start` metres from the base, then a circular arc.

    **Arguments:**

    - `curvature`: $\kappa$ of the arc, 1/m (positive bends towards body $-y$).
    - `start`: arc length from the tube's base at which the arc begins, m.
    """

    starts: Float[Array, " 1"]
    curvatures: Float[Array, " 1"]
    torsions: Float[Array, " 1"]

    def __init__(self, curvature: ArrayLike, start: ArrayLike = 0.0):
        curvature = _as_float_array(curvature, "curvature")
        start = _as_float_array(start, "start")
        _check_scalar(curvature, "Arc", "curvature")
        _check_scalar(start, "Arc", "start")
        self.starts = _leaf(start[None])
        self.curvatures = _leaf(curvature[None])
        self.torsions = _leaf(_zeros_like(curvature[None]))

    @property
    def curvature(self) -> Scalar:
        return self.curvatures[0]

    @property
    def start(self) -> Scalar:
        return self.starts[0]


class Helix(_AbstractPiecewiseConstant):
    r"""Straight for `start` metres from the base, then a helix.

    The helix has constant Frenet--Serret curvature $\kappa$ and torsion $\tau$; its
    radius is $\kappa / (\kappa^2 + \tau^2)$ and pitch $2\pi \tau / (\kappa^2 + \tau^2)$.
    A positive torsion gives a right-handed helix.

    **Arguments:**

    - `curvature`: $\kappa$, 1/m.
    - `torsion`: $\tau$, 1/m.
    - `start`: arc length from the tube's base at which the helix begins, m.
    """

    starts: Float[Array, " 1"]
    curvatures: Float[Array, " 1"]
    torsions: Float[Array, " 1"]

    def __init__(self, curvature: ArrayLike, torsion: ArrayLike, start: ArrayLike = 0.0):
        curvature = _as_float_array(curvature, "curvature")
        torsion = _as_float_array(torsion, "torsion")
        start = _as_float_array(start, "start")
        for value, name in ((curvature, "curvature"), (torsion, "torsion"), (start, "start")):
            _check_scalar(value, "Helix", name)
        self.starts = _leaf(start[None])
        self.curvatures = _leaf(curvature[None])
        self.torsions = _leaf(torsion[None])

    @property
    def curvature(self) -> Scalar:
        return self.curvatures[0]

    @property
    def torsion(self) -> Scalar:
        return self.torsions[0]

    @property
    def start(self) -> Scalar:
        return self.starts[0]


class Piecewise(_AbstractPiecewiseConstant):
    r"""Several sections of constant curvature and torsion.

    The tube is straight from its base to `starts[0]`; section $k$ has curvature
    `curvatures[k]` and torsion `torsions[k]` from `starts[k]` to `starts[k+1]` (the last
    one to the tube's end). A straight section in between is a section with zero
    curvature.

    **Arguments:**

    - `starts`: increasing arc lengths from the base, m.
    - `curvatures`: one per section, 1/m.
    - `torsions`: one per section, 1/m (default: all zero, i.e. planar arcs).
    """

    starts: Float[Array, " sections"]
    curvatures: Float[Array, " sections"]
    torsions: Float[Array, " sections"]

    def __init__(
        self,
        starts: Sequence[float] | ArrayLike,
        curvatures: Sequence[float] | ArrayLike,
        torsions: Sequence[float] | ArrayLike | None = None,
    ):
        starts = _as_float_array(starts, "starts")
        curvatures = _as_float_array(curvatures, "curvatures")
        torsions = (
            _zeros_like(curvatures) if torsions is None else _as_float_array(torsions, "torsions")
        )
        for value, name in ((starts, "starts"), (curvatures, "curvatures"), (torsions, "torsions")):
            if value.ndim != 1:
                raise ValueError(
                    f"Piecewise: `{name}` must be a 1-D sequence, one entry per section; "
                    f"got shape {value.shape}."
                )
        if not (starts.shape == curvatures.shape == torsions.shape):
            raise ValueError(
                "Piecewise: `starts`, `curvatures` and `torsions` must have one entry per "
                f"section; got lengths {starts.shape[0]}, {curvatures.shape[0]}, "
                f"{torsions.shape[0]}."
            )
        if starts.shape[0] == 0:
            raise ValueError("Piecewise: give at least one section (use Straight() for none).")
        concrete = _concrete(starts)
        if concrete is not None and np.any(np.diff(concrete) < 0):
            raise ValueError(f"Piecewise: `starts` must be increasing; got {concrete.tolist()}.")
        self.starts = _leaf(starts)
        self.curvatures = _leaf(curvatures)
        self.torsions = _leaf(torsions)


class AbstractSmoothPrecurvature(AbstractPrecurvature):
    r"""Base class for user-defined precurvatures: subclass it and define `__call__`.

    `__call__(sigma)` must return `(kappa, tau)` as differentiable JAX functions of the
    arc length `sigma` (m, from the tube's base); put any numbers you may want to
    differentiate or vmap over in array fields of the subclass. If the function jumps,
    list the arc lengths in a field `jumps` (an array, possibly empty) and the solver will
    put integration boundaries there.

    !!! Example

        ```python
        class Clothoid(cj.AbstractSmoothPrecurvature):
            rate: jax.Array  # curvature grows linearly with arc length, 1/m^2
            jumps: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(0))

            def __call__(self, sigma):
                return self.rate * sigma, jnp.zeros_like(sigma)
        ```
    """

    jumps: eqx.AbstractVar[Float[Array, " breakpoints"]]

    def breakpoints(self) -> Float[Array, " breakpoints"]:
        return jnp.asarray(self.jumps)

    def section_value(self, sigma, lower, upper) -> tuple[Scalar, Scalar]:
        # Keep the stage inside the open section, so that at a jump the value of the
        # piece being integrated is used. The margin is far below any step size.
        lower = jnp.asarray(lower)
        upper = jnp.asarray(upper)
        margin = 1e-7 * (upper - lower)
        return self(jnp.clip(sigma, lower + margin, upper - margin))

    def torsion_integral(self, sigma: ArrayLike) -> Scalar:
        # Gauss-Legendre on each smooth piece of [0, sigma].
        sigma = jnp.asarray(sigma)
        edges = jnp.concatenate(
            [jnp.zeros((1,)), jnp.clip(self.breakpoints(), 0.0, sigma), sigma[None]]
        )
        edges = jnp.sort(edges)
        total = jnp.zeros((), dtype=edges.dtype)
        for k in range(edges.shape[0] - 1):
            a, b = edges[k], edges[k + 1]
            nodes = a + (b - a) * jnp.asarray(_GL_X, dtype=edges.dtype)
            _, tau = self.section_value(nodes, a, b)
            total = total + (b - a) * jnp.sum(jnp.asarray(_GL_W, dtype=edges.dtype) * tau)
        return total

    @property
    def is_piecewise_constant(self) -> bool:
        return False


def _concrete(value) -> np.ndarray | None:
    """The value as NumPy if it is concrete (not a tracer), else None."""
    try:
        return np.asarray(value)
    except Exception:  # jax.errors.TracerArrayConversionError and friends
        return None


def _check_scalar(value: Array, owner: str, name: str) -> None:
    if value.ndim != 0:
        raise ValueError(f"{owner}: `{name}` must be a scalar; got shape {value.shape}.")
