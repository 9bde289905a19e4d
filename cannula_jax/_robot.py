r"""A concentric-tube robot: its tubes, innermost first, and what is present where.

Arc length $s$ is measured along the backbone from the constraint point $s = 0$ (where
the tubes leave the actuation unit). Tube $i$, translated by $\beta_i \le 0$, occupies
$s \in [\beta_i, \beta_i + L_i]$; the part behind $s = 0$ is held straight and only
twists. Its own arc length is $\sigma = s - \beta_i$.
"""

import math
import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, Bool, Float, TubeVector
from ._precurvature import _concrete
from ._tube import Tube


class NestingWarning(UserWarning):
    """Two tubes could not physically nest (an inner OD larger than the next ID)."""


class Robot(eqx.Module):
    r"""A set of concentric tubes, listed innermost first.

    **Arguments:**

    - `tubes`: a sequence of [`Tube`][]s, the innermost (longest-reaching) first.

    The robot is the *design*; the actuation (rotations $\alpha$ and translations
    $\beta$) is passed to [`solve`][]. Tubes that could not physically nest (an inner OD
    larger than the next tube's ID) give a `NestingWarning`, not an error: the paper's own
    examples idealise three identical tubes as concentric.
    """

    tubes: tuple[Tube, ...]

    def __init__(self, tubes: Sequence[Tube]):
        tubes = tuple(tubes)
        if len(tubes) == 0:
            raise ValueError("Robot: give at least one tube (innermost first).")
        for k, tube in enumerate(tubes):
            if not isinstance(tube, Tube):
                raise TypeError(
                    f"Robot: tube {k + 1} must be a cj.Tube; got {type(tube).__name__}."
                )
        self.tubes = tubes
        for k in range(len(tubes) - 1):
            od = _concrete(tubes[k].outer_diameter)
            id_next = _concrete(tubes[k + 1].inner_diameter)
            if od is not None and id_next is not None and od > id_next:
                warnings.warn(
                    f"Robot: tube {k + 1} (OD {float(od) * 1e3:.3g} mm) does not fit inside "
                    f"tube {k + 2} (ID {float(id_next) * 1e3:.3g} mm); solving as if they "
                    "were concentric.",
                    NestingWarning,
                    stacklevel=4,  # past equinox's __init__ wrappers, to the user's line
                )

    @property
    def num_tubes(self) -> int:
        return len(self.tubes)

    @property
    def bending_stiffness(self) -> TubeVector:
        """$E_i I_i$ of each tube, N m^2."""
        return jnp.stack([t.bending_stiffness for t in self.tubes])

    @property
    def torsional_stiffness(self) -> TubeVector:
        """$G_i J_i$ of each tube, N m^2."""
        return jnp.stack([t.torsional_stiffness for t in self.tubes])

    @property
    def lengths(self) -> TubeVector:
        """Total length $L_i$ of each tube, m."""
        return jnp.stack([t.length for t in self.tubes])

    def is_valid(self):
        """Every tube's parameters in range, as one JAX boolean (traced inside `jit`)."""
        ok = jnp.asarray(True)
        for tube in self.tubes:
            ok = ok & tube.is_valid()
        return ok


def concrete_lengths(robot: Robot) -> np.ndarray | None:
    """The tube lengths as NumPy if they are concrete, else None. A function, not a method:
    on the per-call path of `solve`, an eqx Module's bound method costs tens of
    microseconds to build, and an eager `jnp.stack` more than that. Kept per robot object
    ([`per_robot`][]): reading them back is a transfer per tube on every call."""
    return per_robot(_LENGTHS, robot, None, lambda: _read_lengths(robot))


def _read_lengths(robot: Robot) -> np.ndarray | None:
    lengths = [_concrete(t.length) for t in robot.tubes]
    if any(v is None for v in lengths):
        return None
    lengths = np.array(lengths, dtype=float)
    lengths.flags.writeable = False
    return lengths


#: `concrete_lengths` of the robots seen lately.
_LENGTHS: dict = {}
#: How many robots each [`per_robot`][] memo keeps (the oldest goes first).
PER_ROBOT_SIZE = 64


def per_robot(memo: dict, robot, extra, compute):
    """`compute()`, kept in `memo` per robot object (and the hashable `extra`) where every
    leaf of the robot is a concrete JAX array: an eqx Module cannot be changed, nor can such
    leaves, in place, so the same object has the same numbers. Each entry keeps its robot,
    so its id is not reused while it is there. None is not kept. On the per-call path of
    `solve` this replaces reading the robot's numbers back (a transfer per leaf)."""
    key = (id(robot), extra)
    try:
        same, value = memo[key]
        if same is robot:
            return value
    except (KeyError, TypeError):  # TypeError: an unhashable `extra`
        pass
    value = compute()
    leaves = jax.tree_util.tree_leaves(robot)
    if value is not None and all(
        isinstance(v, jax.Array) and not isinstance(v, jax.core.Tracer) for v in leaves
    ):
        try:
            if len(memo) >= PER_ROBOT_SIZE:
                memo.pop(next(iter(memo)))
            memo[key] = (robot, value)
        except TypeError:
            pass
    return value


#: Tube tips (and other cuts) closer than this fraction of the longest tube are flush: the
#: same cut of the backbone. Lengths computed from measurements or sums of parts rarely come
#: out equal to the last bit (0.0499999... against 0.0500000...2 m).
FLUSH_TOLERANCE = 1e-9


def flush_tolerance(robot: Robot):
    """Absolute tolerance (m) below which two arc lengths of `robot` count as equal."""
    return FLUSH_TOLERANCE * jnp.max(robot.lengths)


def tip_arc_lengths(robot: Robot, translation: TubeVector) -> TubeVector:
    r"""Arc length $\ell_i = \beta_i + L_i$ of each tube's tip, with an inner tip that lies
    behind the next outer one by less than `flush_tolerance` moved onto it (flush)."""
    tips = translation + robot.lengths
    out = [tips[-1]]
    for i in range(robot.num_tubes - 2, -1, -1):
        out.append(jnp.maximum(tips[i], out[-1]))
    return jnp.stack(out[::-1])


class Sections(eqx.Module):
    r"""The backbone $[0, \ell]$ cut at every point where the integrand changes.

    The cuts are $s = 0$, each tube's tip $\beta_i + L_i$ and each precurvature breakpoint
    $\beta_i + b_{ik}$, clipped to $[0, \ell]$ with $\ell$ the innermost tube's tip and
    sorted; cuts closer than `flush_tolerance` are merged (the section between them has zero
    length and is skipped). They are exact functions of $\beta$ (no grid snapping), so the
    shape is differentiable in the translations. Sections of zero length are harmless.
    """

    lower: Float[Array, " sections"]
    upper: Float[Array, " sections"]
    present: Bool[Array, " sections tubes"]


def sections(robot: Robot, translation: TubeVector) -> Sections:
    """Cut the backbone of `robot` at translation `translation` into sections."""
    tips = tip_arc_lengths(robot, translation)
    end = tips[0]
    # A breakpoint known (while tracing) to lie at a tube's base is behind s = 0 and cannot
    # cut a section: dropping it saves a section of integration.
    cuts = [jnp.zeros((1,), dtype=tips.dtype), tips]
    for i, tube in enumerate(robot.tubes):
        with jax.ensure_compile_time_eval():  # concrete where the robot is (see below)
            breakpoints = tube.precurvature.breakpoints().astype(tips.dtype)
        known = _concrete(breakpoints)
        if known is not None:
            breakpoints = breakpoints[np.flatnonzero(known > 0)]
        cuts.append(translation[i] + breakpoints)
    cuts = jnp.sort(jnp.clip(jnp.concatenate(cuts), 0.0, end))
    tolerance = flush_tolerance(robot).astype(tips.dtype)
    # Cuts within the tolerance of the end are the end (the backbone ends exactly at the
    # innermost tip); the others merge onto the cut before them.
    cuts = jnp.where(end - cuts <= tolerance, end, cuts)
    merged = [cuts[0]]
    for k in range(1, cuts.shape[0]):
        merged.append(jnp.where(cuts[k] - merged[-1] <= tolerance, merged[-1], cuts[k]))
    cuts = jnp.stack(merged)
    lower, upper = cuts[:-1], cuts[1:]
    middle = 0.5 * (lower + upper)
    present = middle[:, None] < tips[None, :]
    return Sections(lower=lower, upper=upper, present=present)


def _pair(a: float, b: float) -> tuple[str, str]:
    """`a` and `b` printed with just enough digits to tell them apart."""
    for digits in range(6, 18):
        sa, sb = f"{a:.{digits}g}", f"{b:.{digits}g}"
        if sa != sb:
            return sa, sb
    return sa, sb


def actuation_violations(robot: Robot, rotation, translation) -> list[str]:
    """Messages for every constraint a concrete actuation breaks (empty if valid).

    Lengths are compared with the tolerance `flush_tolerance(robot)`: tips that differ by
    less are flush."""
    n = robot.num_tubes
    alpha = np.asarray(rotation, dtype=float)
    beta = np.asarray(translation, dtype=float)
    lengths = concrete_lengths(robot)
    if lengths is None:
        raise TypeError("actuation_violations: the robot's tube lengths must be concrete.")
    tol = FLUSH_TOLERANCE * float(np.max(lengths))
    if alpha.shape == beta.shape == (n,):
        # The common case first, in plain floats (a few NumPy calls on 3-vectors cost more
        # than the checks): every constraint below, met.
        a, b, ell = alpha.tolist(), beta.tolist(), lengths.tolist()
        tip = [bi + li for bi, li in zip(b, ell)]
        finite = all(math.isfinite(v) for v in a + b)
        if (
            finite
            and b[-1] <= tol
            and tip[-1] >= -tol
            and all(b[i] <= b[i + 1] + tol and tip[i] >= tip[i + 1] - tol for i in range(n - 1))
        ):
            return []
    messages = []
    for name, value in (("rotation", alpha), ("translation", beta)):
        if value.shape != (n,):
            messages.append(
                f"`{name}` must have shape ({n},), one entry per tube (innermost first); "
                f"got shape {value.shape}."
            )
    if messages:
        return messages
    for name, value in (("rotation", alpha), ("translation", beta)):
        bad = np.flatnonzero(~np.isfinite(value))
        if bad.size:
            messages.append(f"`{name}` of tube(s) {(bad + 1).tolist()} is not finite.")
    if messages:
        return messages
    tips = beta + lengths
    if beta[-1] > tol:
        messages.append(
            f"translation of tube {n} (outermost) is {beta[-1]:.6g} m; it must be <= 0 "
            "(the base lies at or behind the constraint point s = 0)."
        )
    for i in range(n - 1):
        if beta[i] > beta[i + 1] + tol:
            a, b = _pair(beta[i], beta[i + 1])
            messages.append(
                f"translation of tube {i + 1} ({a} m) must be <= that of tube "
                f"{i + 2} ({b} m): an inner tube's base lies behind the next outer one's."
            )
        if tips[i] < tips[i + 1] - tol:
            a, b = _pair(tips[i], tips[i + 1])
            messages.append(
                f"tip of tube {i + 1} (s = {a} m) must be at or beyond the tip of "
                f"tube {i + 2} (s = {b} m; tips within {tol:.3g} m count as flush): "
                f"increase translation[{i}] or decrease translation[{i + 1}]."
            )
    if tips[-1] < -tol:
        messages.append(
            f"tip of tube {n} (outermost) is at s = {tips[-1]:.6g} m, behind the constraint "
            f"point: translation[{n - 1}] must be >= {-lengths[-1]:.6g} m."
        )
    return messages


def actuation_is_valid(robot: Robot, rotation: TubeVector, translation: TubeVector):
    """The same constraints as `actuation_violations`, as a traced boolean."""
    tips = translation + robot.lengths
    tol = flush_tolerance(robot)
    ok = jnp.all(jnp.isfinite(rotation)) & jnp.all(jnp.isfinite(translation))
    ok = ok & (translation[-1] <= tol) & (tips[-1] >= -tol)
    if robot.num_tubes > 1:
        ok = ok & jnp.all(translation[:-1] <= translation[1:] + tol)
        ok = ok & jnp.all(tips[:-1] >= tips[1:] - tol)
    return ok
