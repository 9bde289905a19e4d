"""The loaded SciPy baseline (`benchmarks/baselines.py`) against independent numbers.

Pure NumPy/SciPy: the reference equilibria of `tests/data/reference_cases.json` (another
implementation), the unloaded SciPy baseline, and closed forms of beam theory (linear
cantilevers, the circular arc under a tip moment, the elliptic-integral elastica).
"""

import numpy as np
import pytest
from helpers import assert_close, elliptic_elastica, reference_cases, reference_robot, tube

import cannula_jax as cj
from benchmarks import baselines

LOADED = [c for c in reference_cases() if "loaded" in c["tags"]]
# A straight nitinol-like tube of the paper's size and a density for its weight.
OD, ID, E, LENGTH, RHO = 2e-3, 1e-3, 50e9, 0.1, 6450.0
EI = E * np.pi * (OD**4 - ID**4) / 64
AREA = np.pi / 4 * (OD**2 - ID**2)


def loads(case):
    inputs = case["inputs"]
    return dict(
        tip_force=inputs["tip_force_N"],
        tip_moment=inputs["tip_moment_Nm"],
        gravity=inputs.get("gravity_m_s2"),
        densities=[t.get("density_kg_m3", 0.0) for t in inputs["tubes"]],
    )


def straight_robot():
    return cj.Robot([tube(od=OD, id_=ID, E=E, length=LENGTH)])


@pytest.mark.parametrize("case", LOADED, ids=[c["name"] for c in LOADED])
def test_loaded_reference_case(case):
    inputs = case["inputs"]
    (ref,) = case["solutions"]
    grid = case.get("s_grid_m")
    out = baselines.shooting_loaded(
        reference_robot(case),
        inputs["alpha_rad"],
        inputs["beta_m"],
        **loads(case),
        tol=1e-11,
        at=grid,
    )
    assert out["success"]
    # Measured: tip 1e-8 m, torques 1e-9 N m, psi(0) 1e-7 rad, rotation 1.2e-7; the same
    # differences as on the unloaded cases, where this code agrees with `shooting` to 1e-15.
    assert_close("tip_position", out["tip_position"], ref["tip_position_m"], atol=1e-7)
    assert_close("base_torque", out["base_torque"], ref["base_torques_Nm"], atol=1e-8)
    assert_close("base_twist", out["base_twist"], ref["psi_at_s0_rad"], atol=3e-7)
    assert_close("tip_rotation", out["tip_rotation"], ref["tip_rotation_matrix"], atol=3e-7)
    if "elastic_energy_J" in ref:
        assert_close("energy", out["energy"], ref["elastic_energy_J"], atol=0, rtol=1e-6)
    if grid is not None:
        assert_close("backbone", out["backbone"], ref["backbone_p_m"], atol=1e-7)


@pytest.mark.parametrize("name", ["c10", "c13", "c20"])
def test_zero_load_is_the_unloaded_baseline(name):
    (case,) = [c for c in reference_cases() if c["name"].startswith(name)]
    robot = reference_robot(case)
    alpha, beta = case["inputs"]["alpha_rad"], case["inputs"]["beta_m"]
    tip, torque, ok = baselines.shooting(robot, alpha, beta, tol=1e-10)
    out = baselines.shooting_loaded(
        robot, alpha, beta, tip_force=np.zeros(3), tip_moment=np.zeros(3), tol=1e-10
    )
    assert ok and out["success"]
    assert_close("tip_position", out["tip_position"], tip, atol=1e-10)
    assert_close("base_torque", out["base_torque"], torque, atol=1e-10)
    # Without loads the total internal moment vanishes: the base torques sum to zero.
    assert_close("base_moment", out["base_moment"], np.zeros(3), atol=1e-10)
    assert abs(np.sum(out["base_torque"])) < 1e-10


@pytest.mark.parametrize("beta", [0.0, -0.04])
def test_cantilever_under_its_weight(beta):
    # Only the length in front of s = 0 hangs; the transmission is held by the unit.
    out = baselines.shooting_loaded(
        straight_robot(), [0.4], [beta], gravity=[0.0, -9.81, 0.0], densities=[RHO], tol=1e-11
    )
    span = LENGTH + beta
    q = RHO * AREA * 9.81
    # The deflection is 5e-4 of the span: geometric nonlinearity is far below 1e-5.
    assert out["success"]
    assert_close("tip y", out["tip_position"][1], -q * span**4 / (8 * EI), atol=0, rtol=1e-5)
    assert abs(out["tip_position"][0]) < 1e-12


def test_two_tube_cantilever_under_its_weight():
    # Two straight tubes together: the stiffnesses and the weights add.
    od, id_ = (1.0e-3, 1.2e-3), (0.8e-3, 1.1e-3)
    robot = cj.Robot([tube(od=o, id_=i, E=E, length=LENGTH) for o, i in zip(od, id_)])
    out = baselines.shooting_loaded(
        robot,
        [0.0, 1.0],
        [-0.02, -0.02],
        gravity=[9.81, 0.0, 0.0],
        densities=[RHO, 8000.0],
        tol=1e-11,
    )
    q = 9.81 * sum(rho * np.pi / 4 * (o**2 - i**2) for rho, o, i in zip((RHO, 8000.0), od, id_))
    stiffness = sum(E * np.pi * (o**4 - i**4) / 64 for o, i in zip(od, id_))
    span = LENGTH - 0.02
    assert out["success"]
    expected = q * span**4 / (8 * stiffness)
    assert_close("tip x", out["tip_position"][0], expected, atol=0, rtol=1e-5)


def test_small_tip_force():
    F = 1e-2  # deflection 1e-4 of the length
    out = baselines.shooting_loaded(
        straight_robot(), [1.0], [-0.03], tip_force=[0.0, -F, 0.0], tol=1e-11
    )
    span = LENGTH - 0.03
    assert out["success"]
    assert_close("tip y", out["tip_position"][1], -F * span**3 / (3 * EI), atol=0, rtol=1e-5)


def test_tip_moment_bends_a_circular_arc():
    # A pure moment makes the internal moment constant: a circular arc of curvature M/EI
    # (bending towards -y for a moment about +x), exact at any size: here 1 rad of bending.
    span = LENGTH - 0.05
    k = 1.0 / span
    out = baselines.shooting_loaded(
        straight_robot(), [0.3], [-0.05], tip_moment=[k * EI, 0.0, 0.0], tol=1e-11
    )
    assert out["success"]
    expected = [0.0, -(1 - np.cos(k * span)) / k, np.sin(k * span) / k]
    assert_close("tip_position", out["tip_position"], expected, atol=1e-10)


def test_axial_tip_moment_twists_the_inner_tube():
    # Straight tubes do not couple bending and torsion: an axial tip moment is carried by
    # the innermost tube alone, which twists uniformly, its transmission included.
    robot = cj.Robot([tube(od=1.0e-3, id_=0.8e-3, length=LENGTH), tube(od=1.4e-3, id_=1.2e-3)])
    Mz, alpha, beta = 2e-4, np.array([0.3, -1.0]), np.array([-0.03, -0.05])
    out = baselines.shooting_loaded(robot, alpha, beta, tip_moment=[0.0, 0.0, Mz], tol=1e-11)
    GJ = np.array([float(t.torsional_stiffness) for t in robot.tubes])
    assert out["success"]
    assert_close("base_torque", out["base_torque"], [Mz, 0.0], atol=1e-14)
    assert_close("base_twist", out["base_twist"], alpha - beta * [Mz / GJ[0], 0.0], atol=1e-12)
    assert_close("tip_position", out["tip_position"], [0.0, 0.0, LENGTH + beta[0]], atol=1e-12)


@pytest.mark.parametrize("F", [5.0, 10.0])
def test_large_tip_force_is_the_elliptic_elastica(F):
    # F = 10 N bends the tip by 53 deg and shortens the reach by 23%.
    out = baselines.shooting_loaded(
        straight_robot(), [0.0], [0.0], tip_force=[F, 0.0, 0.0], tol=1e-11, load_steps=2
    )
    dx, dz = elliptic_elastica(EI, LENGTH, F)
    assert out["success"]
    assert_close("tip_position", out["tip_position"], [dx, 0.0, LENGTH + dz], atol=1e-10)


def test_planar_elastica_small_force():
    F = 1e-3
    dx, dz = baselines.planar_elastica_cantilever(EI, LENGTH, F)
    assert_close("dx", dx, F * LENGTH**3 / (3 * EI), atol=0, rtol=1e-8)
    # second order: the shortening is int theta^2 / 2 with the linear theta(s)
    assert_close("dz", dz, -(F**2) * LENGTH**5 / (15 * EI**2), atol=0, rtol=1e-4)


@pytest.mark.parametrize("F", [1.0, 5.0, 20.0])
def test_planar_elastica_is_the_elliptic_elastica(F):
    assert_close(
        "tip",
        baselines.planar_elastica_cantilever(EI, LENGTH, F),
        elliptic_elastica(EI, LENGTH, F),
        atol=1e-11,
    )


@pytest.mark.parametrize("axial", [-2.0, 3.0])
def test_oblique_tip_force_is_the_planar_elastica(axial):
    # the planar elastica (checked against the closed form above) with a compressive or a
    # pulling component, which no closed form here covers
    F = 4.0
    out = baselines.shooting_loaded(
        straight_robot(), [0.0], [0.0], tip_force=[F, 0.0, axial], tol=1e-11
    )
    dx, dz = baselines.planar_elastica_cantilever(EI, LENGTH, F, axial)
    assert out["success"]
    assert_close("tip_position", out["tip_position"], [dx, 0.0, LENGTH + dz], atol=1e-9)


def test_backbone_and_warm_start():
    robot, at = straight_robot(), [0.05, 0.0, 0.1, 0.02]
    kwargs = dict(tip_force=[0.0, 3.0, 0.0], tip_moment=[0.0, 0.0, 1e-3], tol=1e-11)
    out = baselines.shooting_loaded(robot, [0.5], [0.0], at=at, **kwargs)
    backbone = baselines.backbone_loaded(robot, [0.5], [0.0], at, guess=out, **kwargs)
    # in the order asked; the ends are the base and the tip
    assert_close("base", backbone[1], np.zeros(3), atol=0)
    assert_close("tip", backbone[2], out["tip_position"], atol=1e-13)
    assert_close("backbone", backbone, out["backbone"], atol=1e-12)
    assert backbone[3, 1] < backbone[0, 1] < backbone[2, 1]
    with pytest.raises(ValueError, match="must lie in"):
        baselines.shooting_loaded(robot, [0.5], [0.0], at=[0.2], **kwargs)
