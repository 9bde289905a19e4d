r"""External loads: a tip wrench and the tubes' own weight (Rucker, Jones & Webster 2010).

All loads are in the world frame. A tip force $f$ (N) and a tip moment $l$ (N m) act on the
innermost tube's tip $s = \ell_1$; gravity $g$ (m/s^2) loads tube $i$ with
$q_i = \rho_iA_i\,g$ per unit length ($A_i = \tfrac\pi4(D_o^2 - D_i^2)$) wherever it lies at
$s \ge 0$ (the part behind the constraint point is carried by the actuation unit). The
loads are *dead*: they keep their direction as the robot deflects, so the internal force at
$s$, the force the distal part exerts on the proximal one, is known in closed form:

$$n(s) = f + \sum_i q_i\,(\ell_i - s)_+ .$$
"""

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array, Float


class Loads(eqx.Module):
    """Tip force (N), tip moment (N m) and gravity (m/s^2), world frame; every one given is
    an array leaf (differentiable, vmappable), and one not given is `None`.

    Which loads are given is static structure: the shooting carries each given load's
    components in the moving frame (`_vector_field`), three numbers per load, and nothing
    for the others. So a derivative with respect to a load needs that load given (a zero
    vector is a load like any other)."""

    tip_force: Float[Array, " 3"] | None = None
    tip_moment: Float[Array, " 3"] | None = None
    gravity: Float[Array, " 3"] | None = None


def make_loads(caller: str, robot, tip_force, tip_moment, gravity, dtype) -> Loads | None:
    """Validate the loads given to `caller` and pack them; `None` when none was given
    (the unloaded model, which has fewer unknowns and is faster)."""
    if tip_force is None and tip_moment is None and gravity is None:
        return None
    values = {}
    for name, value in (("tip_force", tip_force), ("tip_moment", tip_moment), ("gravity", gravity)):
        if value is None:
            values[name] = None
            continue
        if jnp.shape(value) != (3,):
            raise ValueError(
                f"{caller}: `{name}` must be a (3,) vector in the world frame; got shape "
                f"{jnp.shape(value)}."
            )
        values[name] = jnp.asarray(value, dtype)
    if gravity is not None:
        missing = [f"tube {k + 1}" for k, tube in enumerate(robot.tubes) if tube.density is None]
        if missing:
            raise ValueError(
                f"{caller}: `gravity` needs the density of every tube, but "
                f"{', '.join(missing)} {'has' if len(missing) == 1 else 'have'} none: build "
                "the tubes with cj.Tube(..., density=kg_per_m3) (`density_kg_m3` in a robot "
                "file). A tube is never silently weightless."
            )
    return Loads(**values)


def internal_force(loads: Loads, line_mass, tips, present, s) -> Float[Array, " 3"]:
    r"""$n(s) = f + g\sum_i \rho_iA_i(\ell_i - s)$ over the tubes present at $s$
    (`present` is 1 where the tube reaches beyond `s`)."""
    return combined_force(loads.tip_force, loads.gravity, hanging_mass(line_mass, tips, present, s))


def hanging_mass(line_mass, tips, present, s):
    r"""$\sum_i \rho_iA_i(\ell_i - s)$ over the tubes present at $s$, kg: the mass beyond $s$."""
    return jnp.sum(present * line_mass * (tips - s))


def combined_force(tip_force, gravity, mass):
    r"""$f + g\,M$ for the given loads (in any one frame), N; zero if neither is given."""
    terms = [v for v in (tip_force, None if gravity is None else gravity * mass) if v is not None]
    if not terms:
        return jnp.zeros(3, jnp.result_type(mass))
    return sum(terms[1:], terms[0])
