r"""One tube of a concentric-tube robot: geometry, material and precurvature.

Section properties of a circular annulus with outer and inner diameters $D_o, D_i$:

$$I = \frac{\pi}{64}\left(D_o^4 - D_i^4\right), \qquad J = 2I, \qquad
G = \frac{E}{2(1+\nu)},$$

so the bending stiffness is $EI$ and the torsional stiffness $GJ$ (paper, Sec. II:
$k_{i1} = k_{i2} = E_i I_i$, $k_{i3} = G_i J_i$). With a density $\rho$ the tube weighs
$\rho A g$ per metre, $A = \frac{\pi}{4}(D_o^2 - D_i^2)$.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Scalar
from ._precurvature import AbstractPrecurvature, Straight, _as_float_array, _concrete, _leaf


def _field(value, name: str) -> Array:
    # A strong floating dtype (a Python float would give a weakly typed leaf, and robots
    # built from floats and from arrays would then compile separately), converted in NumPy
    # where the value is concrete (see `_as_float_array`).
    array = _as_float_array(value, name)
    if array.ndim != 0:
        raise ValueError(f"Tube: `{name}` must be a scalar; got shape {array.shape}.")
    return _leaf(array)


class Tube(eqx.Module):
    r"""A superelastic tube, described from its base to its tip. SI units throughout.

    **Arguments:**

    - `outer_diameter`, `inner_diameter`: m (`inner_diameter` may be 0 for a wire).
    - `youngs_modulus`: $E$, Pa.
    - `poisson_ratio` *or* `shear_modulus` (exactly one): $\nu$, or $G$ in Pa.
      With $\nu$, $G = E / (2(1+\nu))$.
    - `length`: total length from base to tip, m.
    - `precurvature`: an [`AbstractPrecurvature`][] in the tube's own arc length from its
      base (default: [`Straight`][]).
    - `density`: $\rho$, kg/m^3, or `None` (default) if unknown; needed for gravity.

    Every number is an array leaf, so `jax.grad` and `jax.vmap` see through a `Tube`.
    Invalid values raise `ValueError` naming the field when the tube is built from
    concrete numbers; inside `jit` (an optimiser's step) they flag the result instead
    (`RESULTS.invalid_parameters`, see [`solve`][]).
    """

    outer_diameter: Scalar
    inner_diameter: Scalar
    youngs_modulus: Scalar
    poisson_ratio: Scalar | None
    shear_modulus_: Scalar | None
    length: Scalar
    precurvature: AbstractPrecurvature
    density: Scalar | None

    def __init__(
        self,
        outer_diameter: ArrayLike,
        inner_diameter: ArrayLike,
        youngs_modulus: ArrayLike,
        length: ArrayLike,
        precurvature: AbstractPrecurvature | None = None,
        *,
        poisson_ratio: ArrayLike | None = None,
        shear_modulus: ArrayLike | None = None,
        density: ArrayLike | None = None,
    ):
        if (poisson_ratio is None) == (shear_modulus is None):
            raise ValueError(
                "Tube: give exactly one of `poisson_ratio` and `shear_modulus` "
                "(G = E / (2 (1 + nu)) links them)."
            )
        if precurvature is None:
            precurvature = Straight()
        if not isinstance(precurvature, AbstractPrecurvature):
            raise TypeError(
                "Tube: `precurvature` must be a cannula_jax precurvature such as "
                f"cj.Arc(...) or cj.Straight(); got {type(precurvature).__name__}."
            )
        self.outer_diameter = _field(outer_diameter, "outer_diameter")
        self.inner_diameter = _field(inner_diameter, "inner_diameter")
        self.youngs_modulus = _field(youngs_modulus, "youngs_modulus")
        self.poisson_ratio = (
            None if poisson_ratio is None else _field(poisson_ratio, "poisson_ratio")
        )
        self.shear_modulus_ = (
            None if shear_modulus is None else _field(shear_modulus, "shear_modulus")
        )
        self.length = _field(length, "length")
        self.precurvature = precurvature
        self.density = None if density is None else _field(density, "density")
        # Checked in NumPy where every number is concrete (no JAX program per check).
        leaves = [v for v in jax.tree.leaves(self) if hasattr(v, "shape")]
        host = not any(isinstance(v, jax.core.Tracer) for v in leaves)
        for ok, message in self.constraints(np if host else jnp):
            concrete = _concrete(ok)
            if concrete is not None and not bool(concrete):
                raise ValueError(f"Tube: {message()}")

    def constraints(self, xp=jnp) -> list:
        """`(ok, message)` pairs for every constraint on the tube's numbers: `ok` a JAX
        boolean (concrete or traced), `message()` the text naming the field. With
        `xp=numpy` (concrete numbers only), NumPy booleans."""
        checks = []
        if xp is np:
            # The same checks on host copies of the numbers.
            self = jax.tree.map(np.asarray, self)

        def value(x):
            v = _concrete(x)
            return "a traced value" if v is None else np.asarray(v).tolist()

        fields = [
            ("outer_diameter", self.outer_diameter),
            ("inner_diameter", self.inner_diameter),
            ("youngs_modulus", self.youngs_modulus),
            ("length", self.length),
            ("poisson_ratio", self.poisson_ratio),
            ("shear_modulus", self.shear_modulus_),
            ("density", self.density),
        ]
        for name, x in fields:
            if x is not None:
                checks.append(
                    (xp.isfinite(x), lambda n=name, x=x: f"`{n}` must be finite; got {value(x)}.")
                )
        for name, x in fields:
            if name in ("outer_diameter", "youngs_modulus", "length", "shear_modulus", "density"):
                if x is not None:
                    checks.append(
                        (
                            x > 0,
                            lambda n=name, x=x: (
                                f"`{n}` must be positive (SI units); got {value(x)}."
                            ),
                        )
                    )
        d_in, d_out = self.inner_diameter, self.outer_diameter
        checks.append(
            (
                d_in >= 0,
                lambda: f"`inner_diameter` must be >= 0 (0 for a solid wire); got {value(d_in)}.",
            )
        )
        checks.append(
            (
                d_in < d_out,
                lambda: (
                    "`inner_diameter` must be smaller than `outer_diameter`; got "
                    f"ID {value(d_in)} m >= OD {value(d_out)} m."
                ),
            )
        )
        if self.poisson_ratio is not None:
            nu = self.poisson_ratio
            checks.append(
                (
                    (nu > -1.0) & (nu <= 0.5),
                    lambda: f"`poisson_ratio` must lie in (-1, 0.5]; got {value(nu)}.",
                )
            )
        breakpoints = self.precurvature.breakpoints()
        if breakpoints.shape[0]:
            checks.append(
                (
                    xp.all(xp.isfinite(breakpoints)),
                    lambda: "the precurvature's section starts must be finite.",
                )
            )
            checks.append(
                (
                    xp.all(breakpoints >= 0),
                    lambda: (
                        "the precurvature's `start` must be >= 0 (arc length from the tube's "
                        f"base); got {value(breakpoints)}."
                    ),
                )
            )
            checks.append(
                (
                    xp.all(breakpoints <= self.length),
                    lambda: (
                        "the precurvature's curved part starts beyond the tube's end: start "
                        f"{value(breakpoints)} m > length {value(self.length)} m."
                    ),
                )
            )
        for leaf_name in ("curvatures", "torsions"):
            leaf = getattr(self.precurvature, leaf_name, None)
            if leaf is not None and leaf.shape[0]:
                checks.append(
                    (
                        xp.all(xp.isfinite(leaf)),
                        lambda n=leaf_name: f"the precurvature's `{n}` must be finite.",
                    )
                )
        return checks

    def is_valid(self):
        """All of `constraints()` as one JAX boolean (traced inside `jit`)."""
        ok = jnp.asarray(True)
        for check, _ in self.constraints():
            ok = ok & check
        return ok

    @property
    def shear_modulus(self) -> Scalar:
        """$G$, Pa (from $E$ and $\nu$ when the tube was given a Poisson ratio)."""
        if self.shear_modulus_ is not None:
            return self.shear_modulus_
        return self.youngs_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def second_moment(self) -> Scalar:
        r"""$I = \pi (D_o^4 - D_i^4) / 64$, m^4."""
        return jnp.pi / 64.0 * (self.outer_diameter**4 - self.inner_diameter**4)

    @property
    def polar_moment(self) -> Scalar:
        """$J = 2I$, m^4."""
        return 2.0 * self.second_moment

    @property
    def area(self) -> Scalar:
        r"""Cross-section $A = \pi (D_o^2 - D_i^2) / 4$, m^2."""
        return jnp.pi / 4.0 * (self.outer_diameter**2 - self.inner_diameter**2)

    @property
    def line_mass(self) -> Scalar:
        r"""$\rho A$, kg/m (0 if the density is unknown; gravity then refuses the robot)."""
        if self.density is None:
            # (0 * x rather than zeros_like(x), which would copy a sharding into shard_map.)
            return 0.0 * self.outer_diameter
        return self.density * self.area

    @property
    def bending_stiffness(self) -> Scalar:
        """$EI$, N m^2."""
        return self.youngs_modulus * self.second_moment

    @property
    def torsional_stiffness(self) -> Scalar:
        """$GJ$, N m^2."""
        return self.shear_modulus * self.polar_moment
