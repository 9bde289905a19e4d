r"""What a calibration fits: a flat parameter vector and its map to a robot.

[`calibrate`][] moves an unconstrained vector $z \in \mathbb{R}^p$. Each entry is one
physical quantity $v_k$ through a fixed, elementwise map that builds the physical bounds in
(so that no step of the solver can leave them):

| quantity | map | bound | $z$ measures |
| --- | --- | --- | --- |
| `curvature`, `youngs_modulus`, `shear_modulus`, `density`, `tip_mass` | $v = v_0 e^{z}$ | sign of $v_0$ kept ($\kappa \ge 0$, moduli $> 0$) | a relative change (log) |
| `poisson_ratio` | $v = \tfrac12\,\sigma(z)$ | $0 < \nu < \tfrac12$ | logit |
| `straight_length` | $v = a + (b - a)\,\sigma(z)$ | the curved part stays inside the tube | logit |
| `rotation_offset`, registration rotation | $v = z$ | none | rad |
| `translation_offset`, `tip_offset`, registration translation | $v = 10^{-3} z$ | none | mm |
| entries of a user function's vector | $v = z$ | the user's | as given |

with $\sigma$ the logistic function. Scaled like this, a unit step of any entry is a
comparable change (a factor $e$, a radian, a millimetre), which keeps the damping of
Levenberg--Marquardt meaningful across entries. Everything the user sees is physical and
SI: [`Calibration`][] reports $v$ and its standard error $|dv/dz|\,\mathrm{se}(z)$.

The robot is rebuilt from $z$ with `eqx.tree_at` on the initial robot, so its structure
(tube count, precurvature kinds, sections) is static and every fitted number is an array
leaf: one compilation serves every iterate.

**Names.** A `fit` entry is `"quantity"` (every tube where it applies), `"quantity:K"`
(tube `K`, 1 = innermost) or `"quantity:shared"` (one value for all tubes: a common factor
for the log-mapped quantities, a common value for `poisson_ratio`). The parameters are
then named `curvature:2`, `curvature:2.1` (section 1 of a piecewise tube),
`youngs_modulus:shared`, `tip_offset:x`, `registration_rotation:z`, `p[0]` (entry 0 of a
user function's vector), and so on.
"""

import difflib
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._precurvature import Arc, Helix, Piecewise, Straight
from ._robot import Robot

#: Quantities with one value per tube.
PER_TUBE = (
    "curvature",
    "straight_length",
    "youngs_modulus",
    "poisson_ratio",
    "shear_modulus",
    "density",
    "rotation_offset",
    "translation_offset",
)
#: Quantities that may be `:shared` by all tubes.
SHAREABLE = ("curvature", "youngs_modulus", "poisson_ratio", "shear_modulus", "density")
#: Quantities of the whole robot (no tube index).
GLOBAL = ("tip_offset", "tip_mass")
QUANTITIES = PER_TUBE + GLOBAL

UNITS = {
    "curvature": "1/m",
    "straight_length": "m",
    "youngs_modulus": "Pa",
    "poisson_ratio": "",
    "shear_modulus": "Pa",
    "density": "kg/m^3",
    "rotation_offset": "rad",
    "translation_offset": "m",
    "tip_offset": "m",
    "tip_mass": "kg",
    "registration_rotation": "rad",
    "registration_translation": "m",
    "custom": "",
}
_LOG = ("curvature", "youngs_modulus", "shear_modulus", "density", "tip_mass")
_MM = 1e-3  # linear entries measured in mm
_AXES = "xyz"


class Parameter(NamedTuple):
    """One entry of the parameter vector (static description)."""

    name: str
    quantity: str
    transform: str  # "log", "logistic" or "linear"
    # (tube, sections) pairs it acts on; sections only for curvature
    targets: tuple[tuple[int, tuple[int, ...]], ...] = ()
    index: int = 0  # axis (tip offset, registration) or entry of a user function's vector
    factor: bool = False  # a shared log quantity reported as a factor (initial values differ)

    @property
    def unit(self) -> str:
        return "" if self.factor else UNITS[self.quantity]


class ParameterMap(eqx.Module):
    """The static list of parameters and the numbers of their maps (array leaves)."""

    parameters: tuple[Parameter, ...] = eqx.field(static=True)
    function: Callable | None = eqx.field(static=True)
    num_tubes: int = eqx.field(static=True)
    base: jax.Array  # v_0 (log, linear) or the value reported for z = 0
    lower: jax.Array  # logistic bounds
    upper: jax.Array
    scale: jax.Array  # linear: v = base + scale z
    initial: jax.Array  # z_0

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def size(self) -> int:
        return len(self.parameters)

    def values(self, z):
        r"""The physical values $v(z)$, `(p,)`."""
        out = []
        for k, p in enumerate(self.parameters):
            if p.transform == "log":
                out.append(self.base[k] * jnp.exp(z[k]))
            elif p.transform == "logistic":
                out.append(self.lower[k] + (self.upper[k] - self.lower[k]) * jax.nn.sigmoid(z[k]))
            else:
                out.append(self.base[k] + self.scale[k] * z[k])
        return jnp.stack(out) if out else jnp.zeros((0,), z.dtype)

    def derivatives(self, z):
        r"""$dv_k/dz_k$, `(p,)` (the maps are elementwise)."""
        out = []
        for k, p in enumerate(self.parameters):
            if p.transform == "log":
                out.append(self.base[k] * jnp.exp(z[k]))
            elif p.transform == "logistic":
                s = jax.nn.sigmoid(z[k])
                out.append((self.upper[k] - self.lower[k]) * s * (1 - s))
            else:
                out.append(self.scale[k])
        return jnp.stack(out) if out else jnp.zeros((0,), z.dtype)


class Model(NamedTuple):
    """Everything a parameter vector determines."""

    robot: Robot
    rotation_offset: jax.Array  # (n,) rad, added to the commanded rotations
    translation_offset: jax.Array  # (n,) m, added to the commanded translations
    tip_offset: jax.Array  # (3,) m, the tracked point in the tip frame
    registration_rotation: jax.Array  # (3,) rad, rotation vector applied after the first estimate
    registration_translation: jax.Array  # (3,) m
    tip_mass: jax.Array | None  # kg


def _getter(i: int, leaf: str):
    if leaf == "curvatures":
        return lambda r: r.tubes[i].precurvature.curvatures
    if leaf == "starts":
        return lambda r: r.tubes[i].precurvature.starts
    if leaf == "shear_modulus":
        return lambda r: r.tubes[i].shear_modulus_
    return lambda r, leaf=leaf: getattr(r.tubes[i], leaf)


def build_model(pmap: ParameterMap, z, robot0: Robot, tip_mass0) -> Model:
    """The robot and the other fitted quantities at parameter vector `z`."""
    dtype = z.dtype
    n = pmap.num_tubes
    values = pmap.values(z)
    robot = robot0
    if pmap.function is not None:
        custom = [k for k, p in enumerate(pmap.parameters) if p.quantity == "custom"]
        robot = pmap.function(z[np.asarray(custom, dtype=int)])
    rotation_offset = [jnp.zeros((), dtype)] * n
    translation_offset = [jnp.zeros((), dtype)] * n
    tip_offset = [jnp.zeros((), dtype)] * 3
    reg_rotation = [jnp.zeros((), dtype)] * 3
    reg_translation = [jnp.zeros((), dtype)] * 3
    tip_mass = None if tip_mass0 is None else jnp.asarray(tip_mass0, dtype)
    leaves: dict[tuple[int, str], jax.Array] = {}

    def current(i, leaf):
        if (i, leaf) not in leaves:
            leaves[(i, leaf)] = jnp.asarray(_getter(i, leaf)(robot0), dtype)
        return leaves[(i, leaf)]

    for k, p in enumerate(pmap.parameters):
        q = p.quantity
        if q == "curvature":
            factor = jnp.exp(z[k])
            for i, sections in p.targets:
                curvatures = current(i, "curvatures")
                mask = np.isin(np.arange(curvatures.shape[0]), sections)
                leaves[(i, "curvatures")] = jnp.where(mask, curvatures * factor, curvatures)
        elif q == "straight_length":
            for i, _ in p.targets:
                starts = current(i, "starts")
                leaves[(i, "starts")] = starts + (values[k] - starts[0])
        elif q in ("youngs_modulus", "shear_modulus", "density"):
            for i, _ in p.targets:
                leaves[(i, q)] = current(i, q) * jnp.exp(z[k])
        elif q == "poisson_ratio":
            for i, _ in p.targets:
                leaves[(i, q)] = values[k]
        elif q == "rotation_offset":
            rotation_offset[p.targets[0][0]] = values[k]
        elif q == "translation_offset":
            translation_offset[p.targets[0][0]] = values[k]
        elif q == "tip_offset":
            tip_offset[p.index] = values[k]
        elif q == "registration_rotation":
            reg_rotation[p.index] = values[k]
        elif q == "registration_translation":
            reg_translation[p.index] = values[k]
        elif q == "tip_mass":
            tip_mass = values[k]
    if leaves:
        keys = list(leaves)
        robot = eqx.tree_at(
            lambda r: [_getter(i, leaf)(r) for i, leaf in keys], robot, [leaves[k] for k in keys]
        )
    return Model(
        robot=robot,
        rotation_offset=jnp.stack(rotation_offset),
        translation_offset=jnp.stack(translation_offset),
        tip_offset=jnp.stack(tip_offset),
        registration_rotation=jnp.stack(reg_rotation),
        registration_translation=jnp.stack(reg_translation),
        tip_mass=tip_mass,
    )


# --------------------------------------------------------------------------------------
# Parsing `fit`


def _fail(message: str):
    raise ValueError(f"calibrate: `fit`: {message}")


def _split(item: str, n: int) -> tuple[str, str | int | None]:
    """`"curvature:2"` -> ("curvature", 1) (0-based); `":shared"` -> "shared"."""
    name, _, which = item.strip().partition(":")
    name = name.strip().lower().replace("-", "_").replace(" ", "_")
    if name not in QUANTITIES:
        close = difflib.get_close_matches(name, QUANTITIES, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else "."
        _fail(f"unknown quantity {item!r}: expected one of {', '.join(QUANTITIES)}{hint}")
    which = which.strip().lower()
    if not which:
        return name, None
    if name in GLOBAL:
        _fail(f"{item!r}: `{name}` belongs to the whole robot and takes no tube index.")
    if which == "shared":
        if name not in SHAREABLE:
            _fail(
                f"{item!r}: `{name}` cannot be shared (shared quantities: "
                f"{', '.join(SHAREABLE)}); give it per tube."
            )
        return name, "shared"
    try:
        tube = int(which)
    except ValueError:
        _fail(
            f"{item!r}: expected `{name}:K` with K a tube number (1 = innermost) or "
            f"`{name}:shared`."
        )
    if not 1 <= tube <= n:
        _fail(f"{item!r}: the robot has {n} tubes (1 = innermost); got tube {tube}.")
    return name, tube - 1


def _piecewise_constant(tube) -> bool:
    return isinstance(tube.precurvature, Straight | Arc | Helix | Piecewise)


def _applies(name: str, tube) -> str | None:
    """Why `name` cannot be fitted on `tube` (None if it can)."""
    prec = tube.precurvature
    if name == "curvature":
        if not _piecewise_constant(tube):
            return (
                f"its precurvature is a {type(prec).__name__}; fit its parameters with a "
                "function from a parameter vector to a Robot instead"
            )
        if not np.any(np.asarray(prec.curvatures) != 0):
            return "it is straight (no curvature to scale)"
    if name == "straight_length":
        if not _piecewise_constant(tube) or np.asarray(prec.starts).size == 0:
            return "it has no curved part"
        starts = np.asarray(prec.starts)
        if not (0 < starts[0] and starts[-1] < float(tube.length)):
            return (
                "its curved part starts at its base, or its last section at its tip: the "
                "bound of the fit would be active from the start"
            )
    if name == "density" and getattr(tube, "density", None) is None:
        return (
            "it has no `density` (cj.Tube(..., density=...), needed with `gravity`, comes "
            "with the loads of the force-sensing issue)"
        )
    if name == "poisson_ratio" and tube.poisson_ratio is not None:
        nu = float(tube.poisson_ratio)
        if not 0 < nu < 0.5:
            return f"its Poisson ratio {nu:g} lies outside the fitted range (0, 0.5)"
    return None


def _torsion_name(tube) -> str:
    # `poisson_ratio` and `shear_modulus` both mean the tube's torsional stiffness: fit the
    # one the tube was given (G = E / (2 (1 + nu)) links them).
    return "poisson_ratio" if tube.poisson_ratio is not None else "shear_modulus"


def parse_fit(
    fit,
    robot: Robot,
    *,
    registration: bool,
    initial_parameters=None,
    parameter_names=None,
    tip_mass=None,
    has_gravity: bool = False,
) -> ParameterMap:
    """Turn `calibrate`'s `fit` (plus the registration) into a [`ParameterMap`][]."""
    n = robot.num_tubes
    if isinstance(fit, str):
        fit = [s for s in fit.split(",") if s.strip()]
    elif callable(fit):
        fit = [fit]
    elif not isinstance(fit, Sequence):
        _fail(
            "expected a sequence of names such as ('curvature', 'straight_length'), or a "
            f"function from a parameter vector to a Robot; got {type(fit).__name__}."
        )
    items = list(fit)
    functions = [f for f in items if callable(f) and not isinstance(f, str)]
    names = [f for f in items if isinstance(f, str)]
    if len(functions) + len(names) != len(items):
        bad = [f for f in items if not (callable(f) or isinstance(f, str))]
        _fail(f"entries must be names or one function; got {bad[0]!r}.")
    if len(functions) > 1:
        _fail("give at most one function from a parameter vector to a Robot.")
    function = functions[0] if functions else None

    params: list[Parameter] = []
    base: list[float] = []
    lower: list[float] = []
    upper: list[float] = []
    scale: list[float] = []
    initial: list[float] = []
    claimed: dict[tuple[str, int], str] = {}

    def add(p: Parameter, b=0.0, lo=0.0, hi=1.0, sc=1.0, z0=0.0):
        params.append(p)
        base.append(float(b))
        lower.append(float(lo))
        upper.append(float(hi))
        scale.append(float(sc))
        initial.append(float(z0))

    def claim(quantity: str, tube: int, item: str):
        key = (quantity, tube)
        if key in claimed:
            _fail(f"{item!r} and {claimed[key]!r} both fit `{quantity}` of tube {tube + 1}.")
        claimed[key] = item

    if function is not None:
        if initial_parameters is None:
            _fail(
                "a function from a parameter vector to a Robot needs `initial_parameters` "
                "(the vector to start from)."
            )
        p0 = np.asarray(initial_parameters, dtype=float).reshape(-1)
        labels = (
            [f"p[{j}]" for j in range(p0.size)]
            if parameter_names is None
            else [str(s) for s in parameter_names]
        )
        if len(labels) != p0.size:
            _fail(
                f"`parameter_names` has {len(labels)} entries but `initial_parameters` has "
                f"{p0.size}."
            )
        for j, (label, value) in enumerate(zip(labels, p0)):
            add(Parameter(label, "custom", "linear", index=j), b=0.0, sc=1.0, z0=value)
    elif initial_parameters is not None:
        _fail("`initial_parameters` is only used with a function from a vector to a Robot.")

    for item in names:
        quantity, which = _split(item, n)
        if function is not None and quantity not in (
            "rotation_offset",
            "translation_offset",
            "tip_offset",
            "tip_mass",
        ):
            _fail(
                f"{item!r}: with a function from a parameter vector to a Robot, only the "
                "actuator and tracker quantities (rotation_offset, translation_offset, "
                "tip_offset, tip_mass) may be named as well; put the robot's own parameters "
                "into the function."
            )
        if quantity == "tip_offset":
            for axis in range(3):
                claim("tip_offset", axis, item)
                add(Parameter(f"tip_offset:{_AXES[axis]}", quantity, "linear", index=axis), sc=_MM)
            continue
        if quantity == "tip_mass":
            if not has_gravity:
                _fail(
                    "'tip_mass' needs `gravity=` (m/s^2, world frame) among the solve options: "
                    "a mass is only observable through its weight."
                )
            if tip_mass is None or not float(tip_mass) > 0:
                _fail("'tip_mass' needs a positive initial `tip_mass=` (kg) to start from.")
            claim("tip_mass", 0, item)
            add(Parameter("tip_mass", quantity, "log"), b=float(tip_mass))
            continue
        if quantity == "density" and not has_gravity:
            _fail("'density' needs `gravity=` among the solve options (a weight to observe).")
        if which == "shared":
            _shared(quantity, item, robot, add, claim)
            continue
        tubes = range(n) if which is None else [which]
        added = 0
        for i in tubes:
            tube = robot.tubes[i]
            q = _torsion_name(tube) if quantity in ("poisson_ratio", "shear_modulus") else quantity
            why = _applies(q, tube)
            if why is not None:
                if which is None and q in ("curvature", "straight_length"):
                    continue  # a bare name skips the tubes it does not apply to
                _fail(f"{item!r}: cannot fit `{q}` of tube {i + 1}: {why}.")
            claim(q, i, item)
            added += 1
            _per_tube(q, i, tube, add)
        if added == 0:
            _fail(f"{item!r}: no tube of this robot has a `{quantity}` to fit.")

    if registration:
        for axis in range(3):
            add(
                Parameter(
                    f"registration_rotation:{_AXES[axis]}",
                    "registration_rotation",
                    "linear",
                    index=axis,
                ),
                sc=1.0,
            )
        for axis in range(3):
            add(
                Parameter(
                    f"registration_translation:{_AXES[axis]}",
                    "registration_translation",
                    "linear",
                    index=axis,
                ),
                sc=_MM,
            )
    if not params:
        _fail("nothing to fit: name at least one quantity, or pass registration=True.")
    dtype = jnp.result_type(float)
    return ParameterMap(
        parameters=tuple(params),
        function=function,
        num_tubes=n,
        base=jnp.asarray(base, dtype),
        lower=jnp.asarray(lower, dtype),
        upper=jnp.asarray(upper, dtype),
        scale=jnp.asarray(scale, dtype),
        initial=jnp.asarray(initial, dtype),
    )


def _logit(x: float) -> float:
    return float(np.log(x) - np.log1p(-x))


def _per_tube(q: str, i: int, tube, add) -> None:
    label = f"{q}:{i + 1}"
    if q == "curvature":
        curvatures = np.asarray(tube.precurvature.curvatures)
        sections = np.flatnonzero(curvatures != 0)
        if curvatures.size == 1:
            add(Parameter(label, q, "log", ((i, (0,)),)), b=curvatures[0])
        else:
            for j in sections:
                add(
                    Parameter(f"{label}.{j + 1}", q, "log", ((i, (int(j),)),)),
                    b=curvatures[j],
                )
    elif q == "straight_length":
        starts = np.asarray(tube.precurvature.starts)
        lo, hi = 0.0, float(tube.length) - (starts[-1] - starts[0])
        add(
            Parameter(label, q, "logistic", ((i, ()),)),
            lo=lo,
            hi=hi,
            z0=_logit((starts[0] - lo) / (hi - lo)),
        )
    elif q in ("youngs_modulus", "shear_modulus", "density"):
        leaf = tube.shear_modulus_ if q == "shear_modulus" else getattr(tube, q)
        add(Parameter(label, q, "log", ((i, ()),)), b=float(leaf))
    elif q == "poisson_ratio":
        nu = float(tube.poisson_ratio)
        add(Parameter(label, q, "logistic", ((i, ()),)), lo=0.0, hi=0.5, z0=_logit(nu / 0.5))
    elif q == "rotation_offset":
        add(Parameter(label, q, "linear", ((i, ()),)), sc=1.0)
    elif q == "translation_offset":
        add(Parameter(label, q, "linear", ((i, ()),)), sc=_MM)


def _shared(quantity: str, item: str, robot: Robot, add, claim) -> None:
    tubes = list(robot.tubes)
    if quantity in ("poisson_ratio", "shear_modulus"):
        kinds = {_torsion_name(t) for t in tubes}
        if len(kinds) > 1:
            _fail(
                f"{item!r}: some tubes were given a Poisson ratio and some a shear modulus; "
                "fit them per tube."
            )
        quantity = kinds.pop()
    targets = []
    initial = []
    for i, tube in enumerate(tubes):
        why = _applies(quantity, tube)
        if why is not None:
            if quantity == "curvature" and "straight" in why:
                continue
            _fail(f"{item!r}: cannot fit `{quantity}` of tube {i + 1}: {why}.")
        claim(quantity, i, item)
        if quantity == "curvature":
            curvatures = np.asarray(tube.precurvature.curvatures)
            sections = tuple(int(j) for j in np.flatnonzero(curvatures != 0))
            targets.append((i, sections))
            initial.extend(curvatures[list(sections)].tolist())
        else:
            targets.append((i, ()))
            if quantity == "poisson_ratio":
                initial.append(float(tube.poisson_ratio))
            elif quantity == "shear_modulus":
                initial.append(float(tube.shear_modulus_))
            else:
                initial.append(float(getattr(tube, quantity)))
    if not targets:
        _fail(f"{item!r}: no tube of this robot has a `{quantity}` to fit.")
    same = np.allclose(initial, initial[0], rtol=1e-12, atol=0.0)
    label = f"{quantity}:shared"
    if quantity == "poisson_ratio":
        if not same:
            _fail(
                f"{item!r}: the tubes start from different Poisson ratios {initial}; a shared "
                "ratio needs one common starting value (or fit them per tube)."
            )
        add(
            Parameter(label, quantity, "logistic", tuple(targets)),
            lo=0.0,
            hi=0.5,
            z0=_logit(initial[0] / 0.5),
        )
        return
    # A common factor: equal values stay equal (one material); reported as the common value
    # when they start equal, else as the factor itself.
    add(
        Parameter(label, quantity, "log", tuple(targets), factor=not same),
        b=initial[0] if same else 1.0,
    )
