"""Plots (matplotlib): the backbone, the twist angles, a workspace.

matplotlib is imported only when a plot is drawn, so `import cannula_jax` stays light. Every
function draws into `ax` when given one (so plots compose into the user's figures), else
into a new figure, and returns the Axes (`ax.figure` is the Figure). Nothing here calls
`plt.show()` or picks a backend: saving with `ax.figure.savefig(...)` works under Agg.
Lengths are shown in mm, angles in degrees.
"""

import numpy as np

# One colour per tube, innermost first (matplotlib's tab10 cycle).
_TUBE_COLOURS = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def _colour(i: int) -> str:
    return _TUBE_COLOURS[i % len(_TUBE_COLOURS)]


def _single(solution, what: str):
    """The solution's arrays as NumPy, checking that it is one converged solve."""
    position = np.asarray(solution.position)
    if position.ndim != 2:
        raise ValueError(
            f"{what}: expected one solution; got a batch of shape {position.shape[:-2]}. "
            "Index it first, e.g. jax.tree.map(lambda x: x[0], solutions)."
        )
    if not bool(np.asarray(solution.converged)):
        raise ValueError(f"{what}: the solution did not converge ({solution.message}).")
    return position


def _new_axes(ax, three_d: bool, what: str):
    import matplotlib.pyplot as plt

    if ax is None:
        fig = plt.figure(figsize=(6, 6) if three_d else (6, 4))
        return fig.add_subplot(projection="3d" if three_d else None)
    if three_d != hasattr(ax, "get_zlim"):
        raise ValueError(
            f"{what}: `ax` must be a {'3D' if three_d else '2D'} Axes; create it with "
            + ("fig.add_subplot(projection='3d')." if three_d else "fig.add_subplot().")
        )
    return ax


def _equal_3d(ax, points_mm: np.ndarray) -> None:
    """Equal scaling on all three axes: a cube around the points."""
    points_mm = points_mm[np.all(np.isfinite(points_mm), axis=1)]
    if points_mm.size == 0:
        return
    low, high = points_mm.min(axis=0), points_mm.max(axis=0)
    centre = 0.5 * (low + high)
    half = 0.5 * max(float(np.max(high - low)), 1e-3) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def plot_backbone(
    solution,
    ax=None,
    *,
    tube_names=None,
    frame: bool = True,
    title=None,
    tip_force=None,
    force_scale=None,
):
    """Draw the backbone in 3D, each tube's extent in its own colour.

    Tube $i$ is drawn from $s = 0$ to its tip (`solution.present`), the outer tubes
    thicker, so the innermost tube shows where it alone continues. Axes are in mm, equally
    scaled.

    **Arguments:**

    - `solution`: one converged [`Solution`][] (not a batch).
    - `ax`: a 3D matplotlib Axes to draw into; default a new figure.
    - `tube_names`: labels for the legend (default "tube 1", ...).
    - `frame`: also draw the tip frame's body axes (x red, y green, z blue).
    - `title`: the Axes title.
    - `tip_force`: `(3,)` the tip force the solution was solved with (N, world frame), drawn
      as an arrow from the tip along the force (a `Solution` does not store its loads).
    - `force_scale`: the arrow's length per newton, mm/N. Default: whatever makes it a
      quarter of the backbone's largest extent, so that any force reads clearly (the
      legend gives its magnitude).

    **Returns:** the Axes.
    """
    position = _single(solution, "plot_backbone") * 1e3
    arrow = None
    if tip_force is not None:
        force = np.asarray(tip_force, dtype=float)
        if force.shape != (3,) or not np.all(np.isfinite(force)):
            raise ValueError(
                "plot_backbone: `tip_force` must be a finite (3,) vector (N, world frame); "
                f"got {np.asarray(tip_force).tolist()!r}."
            )
        magnitude = float(np.linalg.norm(force))
        if force_scale is None:
            extent = float(np.ptp(np.concatenate([position, np.zeros((1, 3))]), axis=0).max())
            force_scale = 0.25 * max(extent, 1.0) / magnitude if magnitude > 0 else 0.0
        elif not float(force_scale) > 0:
            raise ValueError(f"plot_backbone: `force_scale` (mm/N) must be > 0; got {force_scale}.")
        arrow = float(force_scale) * force  # mm
    present = np.asarray(solution.present)
    n = present.shape[1]
    names = tube_names if tube_names is not None else [f"tube {i + 1}" for i in range(n)]
    ax = _new_axes(ax, True, "plot_backbone")
    # Outermost first, so that the thinner inner tubes are drawn on top.
    lines = {}
    for i in reversed(range(n)):
        points = position[present[:, i]]
        (lines[i],) = ax.plot(*points.T, color=_colour(i), linewidth=1.2 + 1.3 * i)
    base = ax.scatter(*position[0], color="k", s=12)
    if frame:
        rotation = np.asarray(solution.tip_rotation)
        size = 0.12 * float(np.ptp(position, axis=0).max() or 1.0)
        for axis, colour in zip(range(3), ("r", "g", "b")):
            ax.quiver(*position[-1], *(size * rotation[:, axis]), color=colour, linewidth=1)
    handles, labels = [lines[i] for i in range(n)] + [base], list(names) + ["s = 0"]
    shown = [position, np.zeros((1, 3))]
    if arrow is not None and np.any(arrow):
        handles.append(
            ax.quiver(*position[-1], *arrow, color="k", linewidth=1.5, arrow_length_ratio=0.2)
        )
        labels.append(f"tip force {magnitude:.3g} N")
        shown.append(position[-1] + arrow[None])
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    _equal_3d(ax, np.concatenate(shown))
    ax.legend(handles, labels, loc="upper left")
    if title is not None:
        ax.set_title(title)
    return ax


def plot_twist(solution, ax=None, *, tube_names=None, degrees: bool = True, title=None):
    r"""Plot the twist angles $\psi_i(s)$ of each tube against arc length (the paper's Fig. 4).

    Each tube is drawn where it is present; $\psi_i$ starts at the base angle (plus the
    twist of its transmission) and, for circular tubes, ends with zero slope at the tube's
    tip.

    **Arguments:**

    - `solution`: one converged [`Solution`][].
    - `ax`: a 2D matplotlib Axes; default a new figure.
    - `tube_names`: legend labels. `degrees`: degrees (default) or radians.
    - `title`: the Axes title.

    **Returns:** the Axes.
    """
    _single(solution, "plot_twist")
    s = np.asarray(solution.s) * 1e3
    twist = np.asarray(solution.twist)
    twist = np.rad2deg(twist) if degrees else twist
    present = np.asarray(solution.present)
    n = twist.shape[1]
    names = tube_names if tube_names is not None else [f"tube {i + 1}" for i in range(n)]
    ax = _new_axes(ax, False, "plot_twist")
    for i in range(n):
        ax.plot(s[present[:, i]], twist[present[:, i], i], color=_colour(i), label=names[i])
    ax.set_xlabel("arc length s (mm)")
    ax.set_ylabel(f"twist angle ψ_i ({'deg' if degrees else 'rad'})")
    ax.legend()
    ax.grid(True, alpha=0.3)
    if title is not None:
        ax.set_title(title)
    return ax


def plot_workspace(workspace, ax=None, *, kind: str = "scatter", plane: str = "xz", title=None):
    """Plot the tip positions of a workspace sample.

    **Arguments:**

    - `workspace`: anything with `tip_position` `(N, 3)` (m) and `converged` `(N,)`, and
      optionally `stable` `(N,)`, such as the result of `cj.workspace`. Points that did not
      converge are left out.
    - `ax`: an Axes to draw into (3D for `"scatter"`, 2D for `"density"`); default new.
    - `kind`: `"scatter"`, a 3D scatter, stable tips in blue and unstable ones in red,
      equally scaled; or `"density"`, a 2D histogram of the tips projected onto `plane`.
    - `plane`: `"xy"`, `"xz"` or `"yz"` (for `"density"`).
    - `title`: the Axes title (default: how many points are shown).

    **Returns:** the Axes.
    """
    if kind not in ("scatter", "density"):
        raise ValueError(f'plot_workspace: `kind` must be "scatter" or "density"; got {kind!r}.')
    if plane not in ("xy", "xz", "yz"):
        raise ValueError(f'plot_workspace: `plane` must be "xy", "xz" or "yz"; got {plane!r}.')
    tips = np.asarray(workspace.tip_position).reshape(-1, 3) * 1e3
    converged = np.asarray(workspace.converged).reshape(-1).astype(bool)
    converged &= np.all(np.isfinite(tips), axis=1)
    stable = getattr(workspace, "stable", None)
    stable = converged if stable is None else np.asarray(stable).reshape(-1).astype(bool)
    shown = int(converged.sum())
    ax = _new_axes(ax, kind == "scatter", "plot_workspace")
    if kind == "scatter":
        good, bad = converged & stable, converged & ~stable
        size = max(0.5, min(12.0, 4000.0 / max(shown, 1)))
        ax.scatter(*tips[good].T, s=size, color="#1f77b4", alpha=0.6, label="stable")
        if bad.any():
            ax.scatter(*tips[bad].T, s=size, color="#d62728", alpha=0.8, label="unstable")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        _equal_3d(ax, np.concatenate([tips[converged], np.zeros((1, 3))]))
        ax.legend(loc="upper left")
    else:
        a, b = ("xyz".index(c) for c in plane)
        points = tips[converged]
        bins = int(np.clip(np.sqrt(max(shown, 1)) / 2, 10, 200))
        # cmin=1 leaves empty bins blank, so the reachable region's outline shows.
        *_, image = ax.hist2d(points[:, a], points[:, b], bins=bins, cmap="viridis", cmin=1)
        ax.figure.colorbar(image, ax=ax, label="tips per bin")
        ax.set_xlabel(f"{plane[0]} (mm)")
        ax.set_ylabel(f"{plane[1]} (mm)")
        ax.set_aspect("equal")
    if title is None:
        title = f"workspace: {shown} of {converged.size} samples converged"
    ax.set_title(title)
    return ax


# --------------------------------------------------------------------------------------
# Stability plots (`plot_sweep`, the S-curve) are added below by the stability issue.


def plot_sweep(
    sweep,
    ax=None,
    *,
    tube: int = 1,
    relative_to: int = 0,
    degrees: bool = True,
    label: str | None = None,
    colour: str | None = None,
    title=None,
):
    r"""The S-curve of a [`Sweep`][]: tip angle against base angle, with the snaps.

    Plots $\psi_j(\ell_j) - \psi_k(\ell_k)$ (tube `tube` relative to tube `relative_to`, at
    their tips) against $\alpha_j - \alpha_k$ along the path. Stable states are a solid line,
    unstable ones (if the sweep could only find those) crosses, and each snap a dashed arrow
    from the last state of the folded branch to the state the robot jumps to. Call it twice
    on the same `ax` (a forward and a reversed sweep) to show the hysteresis loop.
    """
    n = np.asarray(sweep.rotation).shape[1]
    for name, index in (("tube", tube), ("relative_to", relative_to)):
        if not 0 <= index < n:
            raise ValueError(f"plot_sweep: `{name}` must be a tube index in [0, {n}); got {index}.")
    ax = _new_axes(ax, False, "plot_sweep")
    scale = 180 / np.pi if degrees else 1.0
    rotation, twist = np.asarray(sweep.rotation), np.asarray(sweep.tip_twist)
    base = (rotation[:, tube] - rotation[:, relative_to]) * scale
    tip = (twist[:, tube] - twist[:, relative_to]) * scale
    stable = np.asarray(sweep.stable)
    snapped = np.asarray(sweep.snapped)
    colour = colour or _colour(tube)
    # Break the line at snaps so that the jump is drawn as an arrow, not a segment.
    pieces = np.split(np.arange(base.size), np.flatnonzero(snapped))
    for k, piece in enumerate(pieces):
        ok = piece[stable[piece]]
        ax.plot(base[ok], tip[ok], "-", color=colour, label=label if k == 0 else None)
        bad = piece[~stable[piece] & np.isfinite(tip[piece])]
        if bad.size:
            ax.plot(base[bad], tip[bad], "x", color=colour)
    for j in np.flatnonzero(snapped):
        ax.annotate(
            "",
            xy=(base[j], tip[j]),
            xytext=(base[j - 1], tip[j - 1]),
            arrowprops=dict(arrowstyle="->", linestyle="--", color=colour),
        )
    unit = "deg" if degrees else "rad"
    ax.set_xlabel(f"base angle alpha_{tube + 1} - alpha_{relative_to + 1} ({unit})")
    ax.set_ylabel(f"tip angle psi_{tube + 1} - psi_{relative_to + 1} at the tips ({unit})")
    ax.grid(True, alpha=0.3)
    if label is not None:
        ax.legend()
    if title is None:
        title = f"{len(np.flatnonzero(snapped))} snap(s) along the path"
    ax.set_title(title)
    return ax


# --------------------------------------------------------------------------------------
# Calibration


def plot_calibration(
    calibration,
    ax=None,
    *,
    kind: str = "tips",
    held_out=None,
    title=None,
):
    r"""Measured against predicted tips of a [`Calibration`][], or the residuals.

    **Arguments:**

    - `calibration`: what [`calibrate`][] returned.
    - `ax`: a 3D Axes for `kind="tips"`, a 2D one for `"residuals"`; default a new figure.
    - `kind`: `"tips"`: the measured points (dots) and the fitted model's (crosses), joined
      by their residuals, tracker frame, mm. `"residuals"`: each measurement's error
      $\|e_j\|$ in mm against its index, after the fit and (faint) before it.
    - `held_out`: optional `(measured, predicted)`, two `(k, 3)` arrays in m (e.g. held-out
      measurements and `calibration.predict(...)` there), drawn in another colour after the
      fitted ones.
    """
    if kind not in ("tips", "residuals"):
        raise ValueError(f"plot_calibration: `kind` must be 'tips' or 'residuals'; got {kind!r}.")
    measured = 1e3 * np.asarray(calibration.measured)
    predicted = 1e3 * np.asarray(calibration.predicted)
    used = np.asarray(calibration.used)
    extra = None
    if held_out is not None:
        extra = [1e3 * np.asarray(a, dtype=float).reshape(-1, 3) for a in held_out]
        if extra[0].shape != extra[1].shape:
            raise ValueError(
                "plot_calibration: `held_out` must be (measured, predicted) of one shape (k, 3)."
            )
    if kind == "tips":
        ax = _new_axes(ax, True, "plot_calibration")
        groups = [("fitted", measured[used], predicted[used], _colour(0))]
        if extra is not None:
            groups.append(("held out", extra[0], extra[1], _colour(1)))
        for label, meas, pred, colour in groups:
            ax.scatter(*meas.T, s=10, color=colour, label=f"measured ({label})")
            ax.scatter(*pred.T, s=14, marker="x", color="k", alpha=0.6)
            for a, b in zip(meas, pred):
                ax.plot(*np.stack([a, b]).T, color=colour, lw=0.6, alpha=0.6)
        ax.scatter([], [], marker="x", color="k", label="predicted")
        _equal_3d(ax, np.concatenate([g[1] for g in groups] + [g[2] for g in groups]))
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.legend(loc="upper left", fontsize=8)
        ax.set_title(title or "tracked tips, tracker frame")
        return ax
    ax = _new_axes(ax, False, "plot_calibration")
    index = np.arange(measured.shape[0])
    before = np.linalg.norm(1e3 * np.asarray(calibration.initial_residuals), axis=1)
    after = np.linalg.norm(measured - predicted, axis=1)
    ax.plot(index[used], before[used], ".", color="grey", alpha=0.4, label="before the fit")
    ax.plot(index[used], after[used], ".", color=_colour(0), label="after the fit")
    if extra is not None:
        k = np.arange(extra[0].shape[0]) + measured.shape[0]
        ax.plot(
            k, np.linalg.norm(extra[0] - extra[1], axis=1), ".", color=_colour(1), label="held out"
        )
    rms = 1e3 * float(calibration.rms_error)
    ax.axhline(rms, color=_colour(0), lw=0.8, ls="--", label=f"RMS {rms:.3g} mm")
    ax.set_yscale("log")
    ax.set_xlabel("measurement")
    ax.set_ylabel("tip error (mm)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title or "residuals")
    return ax
