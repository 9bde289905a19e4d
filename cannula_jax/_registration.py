r"""Rigid registration between the robot's base frame and a tracker's frame.

A tracker (optical or electromagnetic) measures points in its own frame. The robot's model
predicts them in its base frame (`s = 0`, the constraint point; see the README's
Conventions). The two are related by a rigid transform

$$y = R\,p + t, \qquad R \in SO(3),\ t \in \mathbb{R}^3,$$

with $p$ a point in the robot's frame and $y$ the same point in the tracker's frame.
[`Registration`][] holds $(R, t)$. [`calibrate`][] estimates it with the model parameters:
a closed-form first estimate (the weighted Kabsch/Horn solution of
`kabsch`), refined by Levenberg--Marquardt with the rotation written as
$R = \exp(\hat\omega) R_0$ (the exponential map `rotation_from_vector`).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, ArrayLike, Float
from ._vector_field import hat


class Registration(eqx.Module):
    r"""A rigid transform from the robot's base frame to the tracker's frame.

    **Arguments:**

    - `rotation`: `(3, 3)` rotation matrix $R$ (its columns are the robot's base axes in
      tracker coordinates).
    - `translation`: `(3,)` $t$, m: where the robot's base origin ($s = 0$ on the
      backbone) lies in the tracker's frame.

    `registration(points)` maps `(..., 3)` points from the robot's frame to the tracker's,
    $y = R p + t$; `registration.inverse()` is the transform the other way.
    `Registration()` is the identity (the tracker's frame is the robot's base frame).
    """

    rotation: Float[Array, "3 3"]
    translation: Float[Array, " 3"]

    def __init__(self, rotation: ArrayLike | None = None, translation: ArrayLike | None = None):
        dtype = jnp.result_type(float)
        self.rotation = jnp.eye(3, dtype=dtype) if rotation is None else jnp.asarray(rotation)
        self.translation = (
            jnp.zeros(3, dtype=dtype) if translation is None else jnp.asarray(translation)
        )
        if self.rotation.shape != (3, 3):
            raise ValueError(
                f"Registration: `rotation` must be a (3, 3) matrix; got {self.rotation.shape}."
            )
        if self.translation.shape != (3,):
            raise ValueError(
                f"Registration: `translation` must have shape (3,) (m); got "
                f"{self.translation.shape}."
            )

    def __call__(self, points: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """Map points from the robot's base frame to the tracker's frame."""
        points = jnp.asarray(points)
        t = self.translation.reshape((1,) * (points.ndim - 1) + (3,))
        return points @ self.rotation.T + t

    def inverse(self) -> "Registration":
        """The transform from the tracker's frame to the robot's base frame."""
        return Registration(self.rotation.T, -self.rotation.T @ self.translation)

    @property
    def rotation_vector(self) -> Float[Array, " 3"]:
        r"""$\log(R)^\vee$: the rotation's axis times its angle, rad."""
        return rotation_vector(self.rotation)


def rotation_from_vector(w: Float[Array, " 3"]) -> Float[Array, "3 3"]:
    r"""$\exp(\hat w)$ by Rodrigues' formula, differentiable at $w = 0$.

    $\exp(\hat w) = I + a\,\hat w + b\,\hat w^2$ with $a = \sin\theta/\theta$,
    $b = (1 - \cos\theta)/\theta^2$, $\theta = \|w\|$; near $\theta = 0$ their Taylor
    series are used (the closed forms are 0/0 there, and so are their derivatives).
    """
    theta2 = jnp.sum(w * w)
    small = theta2 < 1e-8
    safe2 = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(safe2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe2)
    K = hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * (K @ K)


def rotation_vector(M: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    r"""$\log(M)^\vee$ of rotation matrices (axis times angle, angle in $[0, \pi]$).

    Accurate for angles well below $\pi$, which is what residuals between a prediction and
    a measurement are.
    """
    M = jnp.asarray(M)
    v = 0.5 * jnp.stack(
        [
            M[..., 2, 1] - M[..., 1, 2],
            M[..., 0, 2] - M[..., 2, 0],
            M[..., 1, 0] - M[..., 0, 1],
        ],
        axis=-1,
    )
    sin = jnp.linalg.norm(v, axis=-1)
    cos = 0.5 * (jnp.trace(M, axis1=-2, axis2=-1) - 1.0)
    angle = jnp.arctan2(sin, cos)
    # angle / sin -> 1 as the angle -> 0: keep the division (and its derivative) finite.
    small = sin < 1e-12
    factor = jnp.where(small, 1.0, angle / jnp.where(small, 1.0, sin))
    return factor[..., None] * v


def kabsch(
    source: Float[np.ndarray, "points 3"],
    target: Float[np.ndarray, "points 3"],
    weights: Float[np.ndarray, " points"] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    r"""The rigid transform that best maps `source` onto `target` (weighted least squares).

    Minimises $\sum_i w_i \|R\,p_i + t - y_i\|^2$ over rotations $R$ and translations
    $t$ (Kabsch 1976; Horn 1987): with $\bar p, \bar y$ the weighted centroids and
    $H = \sum_i w_i (p_i - \bar p)(y_i - \bar y)^\top = U \Sigma V^\top$,
    $R = V\,\mathrm{diag}(1, 1, \det VU^\top)\,U^\top$ and $t = \bar y - R\bar p$.

    **Returns:** `(R, t, source_centroid, target_centroid)`, NumPy.
    """
    p = np.asarray(source, dtype=float)
    y = np.asarray(target, dtype=float)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=float)
    w = w / np.sum(w)
    p_bar = w @ p
    y_bar = w @ y
    H = (p - p_bar).T @ (w[:, None] * (y - y_bar))
    U, _, Vt = np.linalg.svd(H)
    # The sign correction keeps R a rotation (not a reflection) when the points are nearly
    # planar or noisy.
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, y_bar - R @ p_bar, p_bar, y_bar
