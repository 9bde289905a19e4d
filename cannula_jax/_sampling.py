r"""Quasi-random points and the map from the unit cube onto the valid actuations.

**Valid translations** (README, "Conventions"): $\beta_1 \le \beta_2 \le \dots \le
\beta_n \le 0$, each tube's tip at or beyond the next outer one's, $\beta_i + L_i \ge
\beta_{i+1} + L_{i+1}$, the outermost tip at or beyond $s = 0$, $\beta_n \ge -L_n$, and
optional user limits $\ell_i \le \beta_i \le h_i$. Every constraint links two neighbouring
tubes, so the set is a chain: with $g_i = L_i - L_{i+1}$,

$$\beta_i \in [\beta_{i+1} - g_i,\ \beta_{i+1}] \cap [\ell_i, h_i].$$

A backward pass (innermost to outermost) tightens each tube's interval to the values for
which every inner tube still has a valid choice, $[\ell'_{i+1}, h'_{i+1}] = [\ell_{i+1},
h_{i+1}] \cap [\ell'_i, h'_i + g_i]$; a forward pass (outermost first) then maps $u_i \in
[0, 1]$ linearly onto each conditional interval. Every point of the cube lands on a valid
actuation and the map is smooth in $u$ (it is also what design optimisation uses to keep
actuations valid, with $u = \mathrm{sigmoid}(z)$).

The map has Jacobian determinant $\prod_i w_i(\beta)$ (the conditional widths), so uniform
$u$ gives a density $\propto 1/\prod_i w_i$ on the translations. When the user limits do
not cut the chain the widths are constant ($w_i = g_i$) and the samples are exactly
uniform; otherwise [`sample_actuations`][] accepts each point with probability
$\prod_i w_i / \prod_i \bar w_i$ ($\bar w_i$ an upper bound of $w_i$), using one more
coordinate of the sequence, which makes them uniform again (rejection sampling).

**Sequences.** Sobol (Gray-code order, Joe & Kuo direction numbers, randomised by a
digital shift from the seed), Halton (radical inverses in the first primes, randomised by
a Cranley--Patterson shift) and plain pseudo-random uniform numbers.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Float
from ._precurvature import _concrete

# Primitive polynomials and initial direction numbers (s, a, m_1..m_s) of Joe & Kuo's
# "new-joe-kuo-6.21201" table for dimensions 2..21 (dimension 1 is van der Corput).
_JOE_KUO = (
    (1, 0, (1,)),
    (2, 1, (1, 3)),
    (3, 1, (1, 3, 1)),
    (3, 2, (1, 1, 1)),
    (4, 1, (1, 1, 3, 3)),
    (4, 4, (1, 3, 5, 13)),
    (5, 2, (1, 1, 5, 5, 17)),
    (5, 4, (1, 1, 5, 5, 5)),
    (5, 7, (1, 1, 7, 11, 19)),
    (5, 11, (1, 1, 5, 1, 1)),
    (5, 13, (1, 1, 1, 3, 11)),
    (5, 14, (1, 3, 5, 5, 31)),
    (6, 1, (1, 3, 3, 9, 7, 49)),
    (6, 13, (1, 1, 1, 15, 21, 21)),
    (6, 16, (1, 3, 1, 13, 27, 49)),
    (6, 19, (1, 1, 1, 15, 7, 5)),
    (6, 22, (1, 3, 1, 15, 13, 25)),
    (6, 25, (1, 1, 5, 5, 19, 61)),
    (7, 1, (1, 3, 7, 11, 23, 15, 103)),
    (7, 4, (1, 3, 7, 13, 13, 15, 69)),
)
_BITS = 32
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73)
MAX_DIMENSIONS = 1 + len(_JOE_KUO)


def _direction_numbers(dimensions: int) -> np.ndarray:
    """`(dimensions, 32)` integers $v_k = m_k 2^{32-k}$."""
    v = np.zeros((dimensions, _BITS), dtype=np.uint64)
    v[0] = [1 << (_BITS - 1 - k) for k in range(_BITS)]
    for d in range(1, dimensions):
        s, a, m_init = _JOE_KUO[d - 1]
        m = list(m_init)
        for k in range(s, _BITS):
            # m_k = 2^s m_{k-s} xor m_{k-s} xor sum_j 2^j a_j m_{k-j}, a_j the bits of a
            value = m[k - s] ^ (m[k - s] << s)
            for j in range(1, s):
                if (a >> (s - 1 - j)) & 1:
                    value ^= m[k - j] << j
            m.append(value)
        v[d] = [m[k] << (_BITS - 1 - k) for k in range(_BITS)]
    return v


def sobol(start: int, count: int, dimensions: int, shift: np.ndarray | None = None):
    """Points `start .. start+count-1` of the Sobol sequence (Gray-code order), `(count, d)`.

    `shift` (`(d,)` unsigned 32-bit integers) is XOR-ed into every point: a digital shift,
    which keeps the net structure of the sequence.
    """
    if dimensions > MAX_DIMENSIONS:
        raise ValueError(
            f"Sobol points are available up to {MAX_DIMENSIONS} dimensions here; "
            f"{dimensions} were asked for. Use method='halton' or 'uniform'."
        )
    v = _direction_numbers(dimensions)
    index = np.arange(start, start + count, dtype=np.uint64)
    gray = index ^ (index >> np.uint64(1))
    x = np.zeros((count, dimensions), dtype=np.uint64)
    for k in range(_BITS):
        bit = ((gray >> np.uint64(k)) & np.uint64(1)).astype(bool)
        x[bit] ^= v[:, k]
    if shift is not None:
        x ^= shift.astype(np.uint64)
    return x.astype(np.float64) / float(1 << _BITS)


def halton(start: int, count: int, dimensions: int, shift: np.ndarray | None = None):
    """Points `start .. start+count-1` of the Halton sequence, `(count, d)`; `shift`
    (`(d,)` in [0, 1)) is added modulo 1."""
    if dimensions > len(_PRIMES):
        raise ValueError(
            f"Halton points are available up to {len(_PRIMES)} dimensions here; "
            f"{dimensions} were asked for. Use method='uniform'."
        )
    out = np.zeros((count, dimensions))
    for d in range(dimensions):
        base = _PRIMES[d]
        i = np.arange(start, start + count, dtype=np.int64)
        f = 1.0
        while np.any(i > 0):
            f /= base
            out[:, d] += f * (i % base)
            i //= base
    if shift is not None:
        out = np.mod(out + shift, 1.0)
    return out


class ActuationLimits(eqx.Module):
    """Per-tube intervals for rotations and (tightened) translations, and gaps."""

    rotation_lower: Float[Array, " tubes"]
    rotation_upper: Float[Array, " tubes"]
    translation_lower: Float[Array, " tubes"]
    translation_upper: Float[Array, " tubes"]
    gaps: Float[Array, " tubes"]  # g_i = L_i - L_{i+1}; the last entry is unused


def _limits_array(xp, value, n, default_lower, default_upper, name):
    if value is None:
        return xp.stack([default_lower, default_upper], axis=-1)
    if xp is np and _concrete(value) is None:
        xp = jnp
    array = xp.asarray(value, dtype=default_lower.dtype if xp is np else jnp.result_type(float))
    if array.shape != (n, 2):
        raise ValueError(
            f"`{name}` must have shape ({n}, 2), one (lower, upper) pair per tube "
            f"(innermost first); got shape {array.shape}."
        )
    concrete = _concrete(array)
    if concrete is not None and np.any(concrete[:, 0] > concrete[:, 1]):
        bad = (np.flatnonzero(concrete[:, 0] > concrete[:, 1]) + 1).tolist()
        raise ValueError(f"`{name}` of tube(s) {bad}: lower limit above upper limit.")
    return array


def actuation_limits(robot, rotation_limits=None, translation_limits=None) -> ActuationLimits:
    r"""Tightened per-tube intervals of the valid actuations (see the module docstring).

    `rotation_limits`, `translation_limits`: `(n, 2)` (lower, upper) per tube, rad and m;
    default rotations $[-\pi, \pi]$ and no translation limits beyond the constraints.
    Raises `ValueError` (when the values are concrete) if no valid translation exists.
    """
    n = robot.num_tubes
    concrete_lengths = [_concrete(t.length) for t in robot.tubes]
    if all(x is not None for x in concrete_lengths):
        # Keep the limits concrete (NumPy) when they can be, also under a trace: the
        # sampler needs them as numbers.
        lengths = np.asarray(concrete_lengths, dtype=np.float64)
    else:
        lengths = robot.lengths
    xp = np if isinstance(lengths, np.ndarray) else jnp
    dtype = lengths.dtype
    rot = _limits_array(
        xp,
        rotation_limits,
        n,
        xp.full((n,), -np.pi, dtype),
        xp.full((n,), np.pi, dtype),
        "rotation_limits",
    )
    tr = _limits_array(
        xp, translation_limits, n, -lengths, xp.zeros((n,), dtype), "translation_limits"
    )
    lower = [None] * n
    upper = [None] * n
    xp = jnp if any(isinstance(x, jax.Array) for x in (rot, tr)) and xp is np else xp
    if xp is jnp:
        rot, tr, lengths = jnp.asarray(rot), jnp.asarray(tr), jnp.asarray(lengths)
    gaps = xp.concatenate([lengths[:-1] - lengths[1:], xp.zeros((1,), dtype)])
    # Structural bounds of every tube: beta_i <= 0 and beta_i >= -L_i (both implied by
    # the chain from the outermost tube, and harmless to state).
    for i in range(n):
        lower[i] = xp.maximum(tr[i, 0], -lengths[i])
        upper[i] = xp.minimum(tr[i, 1], 0.0)
    # Backward pass: tube i+1 must leave tube i a valid choice in [b - g_i, b].
    for i in range(n - 1):
        lower[i + 1] = xp.maximum(lower[i + 1], lower[i])
        upper[i + 1] = xp.minimum(upper[i + 1], upper[i] + gaps[i])
    lo, hi = xp.stack(lower), xp.stack(upper)
    concrete = [_concrete(lo), _concrete(hi), _concrete(gaps)]
    if all(c is not None for c in concrete):
        if np.any(concrete[2][:-1] < 0):
            bad = int(np.flatnonzero(concrete[2][:-1] < 0)[0]) + 1
            raise ValueError(
                f"tube {bad} is shorter than tube {bad + 1}: an inner tube's tip can never "
                "reach beyond the next outer tube's, so no translation is valid."
            )
        if np.any(concrete[0] > concrete[1]):
            raise ValueError(
                "`translation_limits`: no translation satisfies both the limits and the "
                "constraints (beta_1 <= ... <= beta_n <= 0, tips in order, outermost tip "
                ">= 0)."
            )
    return ActuationLimits(rot[:, 0], rot[:, 1], lo, hi, gaps)


def actuation_from_unit(
    limits: ActuationLimits, u: Float[ArrayLike, "*batch actuations"]
) -> tuple[Float[Array, "*batch tubes"], Float[Array, "*batch tubes"], Float[Array, "*batch"]]:
    r"""Map `u` in $[0, 1]^{2n}$ onto valid actuations (smooth, vmappable, differentiable).

    Returns `(rotation, translation, widths)`, `widths` being $\prod_i w_i$, the Jacobian
    determinant of the translation part (see the module docstring).
    """
    return _from_unit(jnp, limits, jnp.asarray(u))


def _from_unit(xp, limits, u):
    # Written once for NumPy (sampling, in float64 whatever JAX's precision, so that the
    # constraints hold exactly) and jax.numpy (differentiable, inside jit).
    n = limits.rotation_lower.shape[0]
    # Explicit leading axes: strict rank promotion forbids broadcasting (n,) against (B, n).
    lead = (1,) * (u.ndim - 1) + (n,)
    lower = limits.rotation_lower.reshape(lead)
    rotation = lower + u[..., :n] * (limits.rotation_upper.reshape(lead) - lower)
    t = u[..., n:]
    beta = [None] * n
    width = xp.ones(u.shape[:-1], u.dtype)
    lo, hi = limits.translation_lower[n - 1], limits.translation_upper[n - 1]
    beta[n - 1] = lo + t[..., n - 1] * (hi - lo)
    width = width * xp.where(hi > lo, hi - lo, 1.0)
    for i in range(n - 2, -1, -1):
        lo = xp.maximum(limits.translation_lower[i], beta[i + 1] - limits.gaps[i])
        hi = xp.minimum(limits.translation_upper[i], beta[i + 1])
        hi = xp.maximum(hi, lo)  # equal only where the interval is a point
        beta[i] = lo + t[..., i] * (hi - lo)
        width = width * xp.where(hi > lo, hi - lo, 1.0)
    return rotation, xp.stack(beta, axis=-1), width


def width_bound(limits: ActuationLimits) -> np.ndarray:
    """An upper bound of the product of conditional widths (for rejection)."""
    lo = np.asarray(limits.translation_lower)
    hi = np.asarray(limits.translation_upper)
    gaps = np.asarray(limits.gaps)
    n = lo.shape[0]
    bound = 1.0
    for i in range(n):
        w = hi[i] - lo[i] if i == n - 1 else min(hi[i] - lo[i], gaps[i])
        if w > 0:
            bound *= w
    return bound


def sample_actuations(
    robot,
    n_samples: int,
    *,
    seed: int = 0,
    method: str = "sobol",
    rotation_limits: ArrayLike | None = None,
    translation_limits: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    r"""`n_samples` valid actuations spread uniformly over the actuation space.

    **Arguments:**

    - `robot`: the [`Robot`][].
    - `n_samples`: how many.
    - `seed`: randomises the sequence (digital shift for Sobol, Cranley--Patterson shift
      for Halton, the generator's seed for `"uniform"`).
    - `method`: `"sobol"` (default), `"halton"` or `"uniform"` (pseudo-random).
    - `rotation_limits`: `(n, 2)` (lower, upper) rad per tube; default $[-\pi, \pi]$.
    - `translation_limits`: `(n, 2)` (lower, upper) m per tube, intersected with the
      constraints $\beta_1 \le \dots \le \beta_n \le 0$, tips in order, outermost tip
      $\ge 0$.

    **Returns:** `(rotation, translation)`, NumPy arrays of shape `(n_samples, n)`, every
    row a valid actuation, uniformly distributed over the valid set (see the module
    docstring for how).
    """
    if method not in ("sobol", "halton", "uniform"):
        raise ValueError(f"`method` must be 'sobol', 'halton' or 'uniform'; got {method!r}.")
    n_samples = int(n_samples)
    if n_samples < 1:
        raise ValueError(f"`n_samples` must be a positive integer; got {n_samples}.")
    limits = actuation_limits(robot, rotation_limits, translation_limits)
    n = robot.num_tubes
    dims = 2 * n + 1  # the last coordinate decides rejection
    rng = np.random.default_rng(seed)
    if method == "sobol":
        shift = rng.integers(0, 1 << _BITS, size=dims, dtype=np.uint64)
        draw = lambda start, count: sobol(start, count, dims, shift)  # noqa: E731
    elif method == "halton":
        shift = rng.random(dims)
        draw = lambda start, count: halton(start, count, dims, shift)  # noqa: E731
    else:
        draw = lambda start, count: rng.random((count, dims))  # noqa: E731
    numpy_limits = jax.tree.map(lambda x: np.asarray(x, dtype=np.float64), limits)
    bound = width_bound(numpy_limits)
    rotations, translations = [], []
    start, have = 0, 0
    while have < n_samples:
        count = max(2 * (n_samples - have), 256)
        u = draw(start, count)
        start += count
        rotation, translation, width = _from_unit(np, numpy_limits, u[:, :-1])
        keep = u[:, -1] * bound <= width * (1 + 1e-12)
        rotations.append(rotation[keep])
        translations.append(translation[keep])
        have += int(keep.sum())
        if start > 10_000 * n_samples + 100_000:
            raise ValueError(
                "sample_actuations: the translation limits leave almost no valid actuations "
                "(rejection accepted too few points); widen them."
            )
    rotation = np.concatenate(rotations)[:n_samples]
    translation = np.concatenate(translations)[:n_samples]
    return rotation, translation
