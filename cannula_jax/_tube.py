r"""One tube of a concentric-tube robot: geometry, material and precurvature.

Section properties of a circular annulus with outer and inner diameters $D_o, D_i$:

$$I = \frac{\pi}{64}\left(D_o^4 - D_i^4\right), \qquad J = 2I, \qquad
G = \frac{E}{2(1+\nu)},$$

so the bending stiffness is $EI$ and the torsional stiffness $GJ$ (paper, Sec. II:
$k_{i1} = k_{i2} = E_i I_i$, $k_{i3} = G_i J_i$).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Scalar
from ._precurvature import AbstractPrecurvature, Straight, _concrete


def _field(value, name: str) -> Array:
    array = jnp.asarray(value)
    if not jnp.issubdtype(array.dtype, jnp.floating):
        array = array.astype(jnp.result_type(float))
    if array.ndim != 0:
        raise ValueError(f"Tube: `{name}` must be a scalar; got shape {array.shape}.")
    return array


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

    Every number is an array leaf, so `jax.grad` and `jax.vmap` see through a `Tube`.
    Invalid values raise `ValueError` naming the field when the tube is built.
    """

    outer_diameter: Scalar
    inner_diameter: Scalar
    youngs_modulus: Scalar
    poisson_ratio: Scalar | None
    shear_modulus_: Scalar | None
    length: Scalar
    precurvature: AbstractPrecurvature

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
        self._validate()

    def _validate(self) -> None:
        values = {
            "outer_diameter": self.outer_diameter,
            "inner_diameter": self.inner_diameter,
            "youngs_modulus": self.youngs_modulus,
            "length": self.length,
            "poisson_ratio": self.poisson_ratio,
            "shear_modulus": self.shear_modulus_,
        }
        concrete = {k: _concrete(v) for k, v in values.items() if v is not None}
        if any(v is None for v in concrete.values()):
            return  # built under a trace: the values are checked where they are concrete
        for name, value in concrete.items():
            if not np.isfinite(value):
                raise ValueError(f"Tube: `{name}` must be finite; got {float(value)}.")
        for name in ("outer_diameter", "youngs_modulus", "length", "shear_modulus"):
            if name in concrete and concrete[name] <= 0:
                raise ValueError(
                    f"Tube: `{name}` must be positive (SI units); got {float(concrete[name])}."
                )
        if concrete["inner_diameter"] < 0:
            raise ValueError(
                "Tube: `inner_diameter` must be >= 0 (0 for a solid wire); "
                f"got {float(concrete['inner_diameter'])}."
            )
        if concrete["inner_diameter"] >= concrete["outer_diameter"]:
            raise ValueError(
                "Tube: `inner_diameter` must be smaller than `outer_diameter`; got "
                f"ID {float(concrete['inner_diameter'])} m >= OD "
                f"{float(concrete['outer_diameter'])} m."
            )
        if "poisson_ratio" in concrete and not (-1.0 < concrete["poisson_ratio"] <= 0.5):
            raise ValueError(
                "Tube: `poisson_ratio` must lie in (-1, 0.5]; got "
                f"{float(concrete['poisson_ratio'])}."
            )
        breakpoints = _concrete(self.precurvature.breakpoints())
        if breakpoints is not None and breakpoints.size:
            if not np.all(np.isfinite(breakpoints)):
                raise ValueError("Tube: the precurvature's section starts must be finite.")
            if np.any(breakpoints < 0):
                raise ValueError(
                    "Tube: the precurvature's `start` must be >= 0 (arc length from the "
                    f"tube's base); got {breakpoints.tolist()}."
                )
            if np.any(breakpoints > concrete["length"]):
                raise ValueError(
                    "Tube: the precurvature's curved part starts beyond the tube's end: "
                    f"start {breakpoints.max()} m > length {float(concrete['length'])} m."
                )
        for leaf_name in ("curvatures", "torsions"):
            leaf = getattr(self.precurvature, leaf_name, None)
            leaf = None if leaf is None else _concrete(leaf)
            if leaf is not None and not np.all(np.isfinite(leaf)):
                raise ValueError(f"Tube: the precurvature's `{leaf_name}` must be finite.")

    @property
    def shear_modulus(self) -> Scalar:
        """$G$, Pa (from $E$ and $\\nu$ when the tube was given a Poisson ratio)."""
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
    def bending_stiffness(self) -> Scalar:
        """$EI$, N m^2."""
        return self.youngs_modulus * self.second_moment

    @property
    def torsional_stiffness(self) -> Scalar:
        """$GJ$, N m^2."""
        return self.shear_modulus * self.polar_moment
