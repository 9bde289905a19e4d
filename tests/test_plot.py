"""Plots: each writes a non-empty image, draws into a given Axes, and shows the right data."""

import types

import jax
import matplotlib
import numpy as np
import pytest
from helpers import assert_close

import cannula_jax as cj

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def staggered(test_robot):
    return cj.solve(test_robot, np.deg2rad([40.0, -30.0, 10.0]), cj.examples.TEST_ROBOT_TRANSLATION)


def assert_png(ax, path):
    ax.figure.savefig(path)
    data = path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 5000


def test_plot_backbone_draws_each_tube_to_its_tip(staggered, tmp_path):
    ax = cj.plot_backbone(staggered, tube_names=["a", "b", "c"])
    assert hasattr(ax, "get_zlim") and ax.get_xlabel() == "x (mm)"
    assert_png(ax, tmp_path / "backbone.png")
    # Tubes are drawn outermost first; tube i ends at its tip, s = beta_i + L_i.
    tips = cj.examples.TEST_ROBOT_TRANSLATION + np.array([0.25, 0.20, 0.13])
    s = np.asarray(staggered.s)
    position = np.asarray(staggered.position)
    lines = ax.get_lines()[:3][::-1]  # back to innermost first
    for i, line in enumerate(lines):
        x, y, z = line.get_data_3d()
        end = np.flatnonzero(np.isclose(s, tips[i], atol=1e-12))[-1]
        assert_close(
            f"tube {i + 1} end (mm)", [x[-1], y[-1], z[-1]], position[end] * 1e3, atol=1e-9
        )
        assert_close(f"tube {i + 1} start (mm)", [x[0], y[0], z[0]], [0.0, 0.0, 0.0], atol=1e-12)
    # Equal scaling: the three axis ranges are the same.
    spans = [np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())]
    assert_close("axis spans", spans, [spans[0]] * 3, atol=1e-9)
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["a", "b", "c", "s = 0"]


def test_plot_backbone_draws_the_tip_force_as_an_arrow(staggered, tmp_path):
    # The arrow only needs the tip: an unloaded solution serves (no loaded compilation).
    force = np.array([0.0, 0.03, -0.04])  # 0.05 N
    ax = cj.plot_backbone(staggered, tip_force=force)
    assert_png(ax, tmp_path / "force.png")
    assert ax.get_legend().get_texts()[-1].get_text() == "tip force 0.05 N"
    tip = np.asarray(staggered.tip_position) * 1e3
    points = np.concatenate([np.asarray(staggered.position) * 1e3, np.zeros((1, 3))])
    extent = np.ptp(points, axis=0)

    def shaft(ax):
        # The last quiver is the force; its first segment is the shaft, head end first
        # (Line3DCollection keeps the 3D segments in `_segments3d`).
        end, start = np.asarray(ax.collections[-1]._segments3d)[0]
        return start, end - start

    start, arrow = shaft(ax)
    assert_close("arrow start (mm)", start, tip, atol=1e-9)
    # By default a quarter of the backbone's largest extent, along the force.
    assert_close("arrow (mm)", arrow, 0.25 * extent.max() * force / 0.05, atol=1e-9)
    # With a scale in mm/N; the equal-scaled view includes the arrow's head.
    ax = cj.plot_backbone(staggered, tip_force=force, force_scale=2000.0)
    _, arrow = shaft(ax)
    assert_close("scaled arrow (mm)", arrow, 2000.0 * force, atol=1e-9)
    head = tip + arrow
    for axis, (low, high) in zip(head, (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())):
        assert low <= axis <= high
    with pytest.raises(ValueError, match="tip_force"):
        cj.plot_backbone(staggered, tip_force=[1.0, 0.0])
    with pytest.raises(ValueError, match="force_scale"):
        cj.plot_backbone(staggered, tip_force=force, force_scale=-1.0)


def test_plot_twist_starts_at_the_base_twist(paper_robot, tmp_path):
    sol = cj.solve(paper_robot, cj.examples.PAPER_FIG3_ROTATION)
    fig, (left, right) = plt.subplots(1, 2)
    ax = cj.plot_twist(sol, ax=right)
    assert ax is right
    assert_png(ax, tmp_path / "twist.png")
    # The paper's Fig. 4: psi_i(0) are the base angles (no transmissions here).
    starts = [line.get_ydata()[0] for line in ax.get_lines()]
    assert_close("psi_i(0) (deg)", starts, [90.0, 60.0, -45.0], atol=1e-10)
    assert ax.get_lines()[0].get_xdata()[-1] == pytest.approx(100.0)


def test_plot_workspace_scatter_and_density(tmp_path):
    # A synthetic workspace: points on a hemisphere, one failed, two unstable.
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(300, 3))
    direction[:, 2] = np.abs(direction[:, 2])
    tips = 0.1 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    converged = np.ones(300, bool)
    converged[0] = False
    tips[0] = np.nan
    stable = np.ones(300, bool)
    stable[[5, 6]] = False
    ws = types.SimpleNamespace(tip_position=tips, converged=converged, stable=stable)
    ax = cj.plot_workspace(ws)
    assert_png(ax, tmp_path / "scatter.png")
    stable_points, unstable_points = ax.collections[:2]
    assert len(stable_points.get_offsets()) == 297 and len(unstable_points.get_offsets()) == 2
    assert ax.get_title() == "workspace: 299 of 300 samples converged"
    ax = cj.plot_workspace(ws, kind="density", plane="xy")
    assert_png(ax, tmp_path / "density.png")
    assert ax.get_xlabel() == "x (mm)" and ax.get_ylabel() == "y (mm)"


def test_plot_errors(staggered):
    with pytest.raises(ValueError, match="3D Axes"):
        cj.plot_backbone(staggered, ax=plt.figure().add_subplot())
    with pytest.raises(ValueError, match="2D Axes"):
        cj.plot_twist(staggered, ax=plt.figure().add_subplot(projection="3d"))
    batch = jax.tree.map(lambda x: np.stack([x, x]), staggered)
    with pytest.raises(ValueError, match="expected one solution"):
        cj.plot_backbone(batch)
    ws = types.SimpleNamespace(tip_position=np.zeros((1, 3)), converged=np.ones(1, bool))
    with pytest.raises(ValueError, match='"scatter" or "density"'):
        cj.plot_workspace(ws, kind="hexbin")


def test_plot_sweep_draws_the_s_curve_and_its_snap(tmp_path):
    # A synthetic sweep (no solve): the tip angle lags the base angle, then jumps at k = 30.
    alpha = np.linspace(0.0, 2 * np.pi, 61)
    lag = np.where(np.arange(61) < 30, 0.5 * alpha, alpha + 0.3)
    rotation = np.stack([np.zeros(61), alpha], axis=1)
    tip_twist = np.stack([np.zeros(61), lag], axis=1)
    snapped = np.zeros(61, bool)
    snapped[30] = True
    sweep = types.SimpleNamespace(
        rotation=rotation, tip_twist=tip_twist, stable=np.ones(61, bool), snapped=snapped
    )
    ax = cj.plot_sweep(sweep)
    assert_png(ax, tmp_path / "sweep.png")
    before, after = ax.get_lines()[:2]  # the line is broken at the snap
    assert_close("before the snap (deg)", before.get_ydata(), np.rad2deg(lag[:30]), atol=1e-12)
    assert_close("after the snap (deg)", after.get_ydata(), np.rad2deg(lag[30:]), atol=1e-12)
    assert len(ax.texts) == 1  # one arrow, the snap
