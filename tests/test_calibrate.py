"""Calibration: synthetic recovery, identifiability, exact Jacobians, the pieces.

Expectations are independent of the code under test: the synthetic measurements come from
`cj.sweep` / `cj.solve` on a robot with known parameters, a known registration
(`scipy.spatial.transform`) and seeded noise; the Jacobian is compared with central
differences; the registration with a transform built by SciPy. Fits are shared through
module fixtures: each distinct problem costs one compilation of the fit.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    CALIBRATION_NOISE as NOISE,
    assert_recovered,
    rotation_matrix,
    scaled_curvatures,
    synthetic_measurements,
    tube,
    two_tube_near_threshold,
)

import cannula_jax as cj
from cannula_jax import _parameters
from cannula_jax._registration import kabsch, rotation_from_vector, rotation_vector

# --------------------------------------------------------------------------------------
# A multistable robot measured along a rotation path (snaps included)


PATH_POINTS = 120
PATH_TRAIN = 84  # the rest of the path is held out, predicted continuing from the fit
ROTATION_OFFSET_2 = np.deg2rad(4.0)
REGISTRATION = ([0.2, -0.1, 0.4], [0.01, 0.02, 0.30])


@pytest.fixture(scope="module")
def multistable():
    # Two fully overlapping tubes 30 % past their snapping threshold, with 50 mm
    # transmissions: rotating the outer tube a full turn, the robot snaps once.
    robot, translation, _ = two_tube_near_threshold(1.3, transmission=0.05)
    angle = np.linspace(0.0, 2 * np.pi, PATH_POINTS)
    commanded = np.stack([0 * angle, angle], 1)
    # The robot's actuator 2 is off by ROTATION_OFFSET_2: it reaches commanded + offset.
    actual = commanded + np.array([0.0, ROTATION_OFFSET_2])
    R, t = rotation_matrix(REGISTRATION[0]), np.array(REGISTRATION[1])
    measured, _, noise = synthetic_measurements(
        robot, actual, translation, rotation=R, translation=t, noise=NOISE, seed=1
    )
    snaps = cj.sweep(robot, actual, np.broadcast_to(translation, actual.shape)).snap_indices
    start = scaled_curvatures(robot, (1.2, 0.85))  # 20 % and 15 % off
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = cj.calibrate(
            start,
            commanded[:PATH_TRAIN],
            translation,
            measured[:PATH_TRAIN],
            fit=["curvature", "rotation_offset:2"],
        )
    predicted = cal.predict(commanded[PATH_TRAIN:], translation)
    return dict(
        robot=robot,
        translation=translation,
        commanded=commanded,
        measured=measured,
        noise=noise,
        snaps=snaps,
        cal=cal,
        predicted=predicted,
        R=R,
        t=t,
    )


def test_multistable_path_snaps_within_the_fitted_part(multistable):
    snaps = multistable["snaps"]
    assert snaps.size == 1 and 0 < snaps[0] < PATH_TRAIN, snaps


def test_multistable_recovery_within_three_standard_errors(multistable):
    cal, robot = multistable["cal"], multistable["robot"]
    assert cal.converged, cal.message
    truth = {
        "curvature:1": float(robot.tubes[0].precurvature.curvature),
        "curvature:2": float(robot.tubes[1].precurvature.curvature),
        "rotation_offset:2": ROTATION_OFFSET_2,
    }
    assert_recovered(cal, truth)
    # The fitted values are also in the robot.
    for i in range(2):
        fitted = float(cal.robot.tubes[i].precurvature.curvature)
        assert fitted == pytest.approx(cal.values[cal.names.index(f"curvature:{i + 1}")])
    # The registration: within a few standard errors of the truth (0.1 mm noise over a
    # ~60 mm path: a few 1e-4 rad, a few 1e-5 m).
    R = np.asarray(cal.registration.rotation)
    angle = np.linalg.norm(np.asarray(rotation_vector(jnp.asarray(R.T @ multistable["R"]))))
    assert angle < 3e-3
    assert np.abs(np.asarray(cal.registration.translation) - multistable["t"]).max() < 3e-4


def test_multistable_fit_and_held_out_rms_at_the_noise_level(multistable):
    cal = multistable["cal"]
    noise = multistable["noise"]
    rms = lambda e: np.sqrt(np.mean(np.sum(e**2, axis=1)))  # noqa: E731
    # The fit: what is left is the noise (a few parameters absorb a little of it).
    assert cal.rms_error == pytest.approx(rms(noise[:PATH_TRAIN]), rel=0.1)
    assert cal.initial_rms_error > 10 * cal.rms_error
    # Held out, continuing along the path from the last fitted point: within 10 % of the
    # noise actually added there (and of the nominal sqrt(3) sigma).
    held_out = multistable["measured"][PATH_TRAIN:] - multistable["predicted"]
    assert rms(held_out) == pytest.approx(rms(noise[PATH_TRAIN:]), rel=0.1)
    assert rms(held_out) == pytest.approx(np.sqrt(3) * NOISE, rel=0.2)


def test_multistable_statistics_are_consistent(multistable):
    cal = multistable["cal"]
    p = len(cal.names)
    assert cal.covariance.shape == cal.correlation.shape == (p, p)
    np.testing.assert_allclose(np.diag(cal.correlation), 1.0, rtol=1e-10)
    np.testing.assert_allclose(np.sqrt(np.diag(cal.covariance)), cal.standard_errors)
    assert np.all(np.abs(cal.correlation) <= 1 + 1e-12)
    # sigma estimates the noise per coordinate.
    assert cal.sigma == pytest.approx(NOISE, rel=0.15)
    assert cal.residuals.shape == (PATH_TRAIN, 3)
    np.testing.assert_allclose(cal.residuals, cal.measured - cal.predicted)
    assert "curvature:1" in cal.summary() and "RMS" in cal.summary()


# --------------------------------------------------------------------------------------
# The 3-tube test robot at random actuations, each solved on its own


TRAIN, HELD_OUT = 60, 40
TIP_OFFSET = np.array([0.4e-3, -0.3e-3, 1.5e-3])


@pytest.fixture(scope="module")
def random_actuations(test_robot):
    # Relative rotations within +-90 deg: a single stable equilibrium at each actuation, so
    # that solving each on its own (path=False) is what the robot did. (With any relative
    # rotation this robot has two stable equilibria at some actuations, and which one a
    # measurement saw depends on how the robot got there: that is what path=True is for.)
    limits = np.tile([-np.pi / 4, np.pi / 4], (3, 1))
    rotation, translation = cj.sample_actuations(
        test_robot, TRAIN + HELD_OUT, seed=3, rotation_limits=limits
    )
    rotation, translation = np.asarray(rotation), np.asarray(translation)
    R, t = rotation_matrix([-0.5, 0.3, 1.1]), np.array([0.2, -0.1, 0.05])
    measured, _, noise = synthetic_measurements(
        test_robot,
        rotation,
        translation,
        rotation=R,
        translation=t,
        tip_offset=TIP_OFFSET,
        noise=NOISE,
        seed=2,
        path=False,
    )
    start = scaled_curvatures(test_robot, (1.25, 0.8, 1.1))
    start = eqx.tree_at(
        lambda r: [t.precurvature.starts for t in r.tubes],
        start,
        [t.precurvature.starts * f for t, f in zip(start.tubes, (1.1, 0.9, 1.15))],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = cj.calibrate(
            start,
            rotation[:TRAIN],
            translation[:TRAIN],
            measured[:TRAIN],
            fit=["curvature", "straight_length", "tip_offset"],
            path=False,
        )
    predicted = cal.predict(rotation[TRAIN:], translation[TRAIN:])
    return dict(measured=measured, noise=noise, cal=cal, predicted=predicted)


@pytest.mark.slow  # ~150 s; recovery with a registration: the multistable path above
def test_random_actuations_recovery(random_actuations, test_robot):
    cal = random_actuations["cal"]
    assert cal.converged, cal.message
    truth = {}
    for i, t in enumerate(test_robot.tubes):
        truth[f"curvature:{i + 1}"] = float(t.precurvature.curvature)
        truth[f"straight_length:{i + 1}"] = float(t.precurvature.start)
    for axis, value in zip("xyz", TIP_OFFSET):
        truth[f"tip_offset:{axis}"] = value
    assert_recovered(cal, truth)
    rms = lambda e: np.sqrt(np.mean(np.sum(e**2, axis=1)))  # noqa: E731
    held_out = random_actuations["measured"][TRAIN:] - random_actuations["predicted"]
    assert rms(held_out) == pytest.approx(rms(random_actuations["noise"][TRAIN:]), rel=0.1)


# --------------------------------------------------------------------------------------
# Pieces: registration, parameter map, measurement files


def test_kabsch_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(30, 3))
    R, t = rotation_matrix([0.3, -1.2, 2.0]), np.array([1.0, -2.0, 0.5])
    w = rng.uniform(0.5, 2.0, 30)
    R_fit, t_fit, _, _ = kabsch(p, p @ R.T + t, w)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)


def test_rotation_vector_and_exponential_are_inverse_and_match_scipy():
    for v in ([0.3, -1.2, 2.0], [1e-9, 0.0, 2e-9], [0.0, 0.0, 0.0], [2.5, 0.5, -0.5]):
        M = np.asarray(rotation_from_vector(jnp.asarray(v)))
        np.testing.assert_allclose(M, rotation_matrix(v), atol=1e-12)
        np.testing.assert_allclose(np.asarray(rotation_vector(jnp.asarray(M))), v, atol=1e-9)
    # Derivatives at zero are finite (Taylor branch).
    J = jax.jacfwd(rotation_from_vector)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(J)))
    reg = cj.Registration(rotation_matrix([0.1, 0.2, 0.3]), [1.0, 2.0, 3.0])
    p = np.array([[0.1, 0.2, 0.3], [1.0, 0.0, -1.0]])
    np.testing.assert_allclose(np.asarray(reg.inverse()(reg(p))), p, atol=1e-12)


def test_parameter_map_starts_at_the_robot_and_keeps_its_bounds(test_robot):
    pmap = _parameters.parse_fit(
        [
            "curvature",
            "straight_length",
            "youngs_modulus",
            "poisson_ratio:shared",
            "rotation_offset",
            "translation_offset:2",
            "tip_offset",
        ],
        test_robot,
        registration=True,
    )
    model = _parameters.build_model(pmap, pmap.initial, test_robot, None)
    for a, b in zip(jax.tree.leaves(model.robot), jax.tree.leaves(test_robot)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14)
    assert np.all(np.asarray(model.rotation_offset) == 0)
    np.testing.assert_allclose(
        np.asarray(pmap.values(pmap.initial))[pmap.names.index("straight_length:2")], 0.12
    )
    for extreme in (-40.0, 40.0):
        model = _parameters.build_model(pmap, jnp.full(pmap.size, extreme), test_robot, None)
        for t in model.robot.tubes:
            start = float(t.precurvature.start)
            assert 0.0 <= start <= float(t.length)
            assert float(t.precurvature.curvature) >= 0
            assert float(t.youngs_modulus) > 0
            assert 0 <= float(t.poisson_ratio) <= 0.5
    assert pmap.names[:3] == ("curvature:1", "curvature:2", "curvature:3")
    assert "registration_translation:z" in pmap.names


@pytest.mark.parametrize(
    "fit, message",
    [
        (["curvture"], "did you mean 'curvature'"),
        (["curvature:4"], "has 3 tubes"),
        (["curvature", "curvature:2"], "both fit `curvature` of tube 2"),
        (["tip_offset:2"], "takes no tube index"),
        (["rotation_offset:shared"], "cannot be shared"),
        (["density"], "needs `gravity=`"),
        ([], "nothing to fit"),
    ],
)
def test_bad_fit_names_the_problem(test_robot, fit, message):
    with pytest.raises(ValueError, match=message):
        _parameters.parse_fit(fit, test_robot, registration=False)


def test_curvature_of_a_straight_tube_is_an_error():
    robot = cj.Robot([tube(precurvature=cj.Arc(10.0, 0.05)), tube(od=3e-3, id_=2.5e-3)])
    assert _parameters.parse_fit(["curvature"], robot, registration=False).names == ("curvature:1",)
    with pytest.raises(ValueError, match="tube 2: it is straight"):
        _parameters.parse_fit(["curvature:2"], robot, registration=False)


def test_calibrate_checks_its_inputs(test_robot):
    rotations = np.zeros((4, 3))
    translations = np.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    with pytest.raises(ValueError, match=r"measured_tip_positions.*\(4, 3\)"):
        cj.calibrate(test_robot, rotations, translations, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"rotations.*\(m, 3\)"):
        cj.calibrate(test_robot, np.zeros((4, 2)), translations, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="weights"):
        cj.calibrate(test_robot, rotations, translations, np.zeros((4, 3)), weights=np.zeros(4))
    with pytest.raises(ValueError, match="`branch` is chosen by calibrate"):
        cj.calibrate(test_robot, rotations, translations, np.zeros((4, 3)), branch="stable")


def test_measurement_file_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    rotations = rng.uniform(-3, 3, (5, 2))
    translations = -rng.uniform(0.01, 0.05, (5, 2))
    tips = rng.normal(size=(5, 3)) * 0.05
    frames = np.stack([rotation_matrix(v) for v in rng.normal(size=(5, 3))])
    weights = rng.uniform(0, 2, 5)
    path = tmp_path / "m.csv"
    cj.save_measurements(
        path, rotations, translations, tips, tip_rotations=frames, weights=weights, comment="x"
    )
    data = cj.load_measurements(path)
    np.testing.assert_allclose(data.rotations, rotations, rtol=1e-14)
    np.testing.assert_allclose(data.translations, translations, rtol=1e-14)
    np.testing.assert_allclose(data.tip_positions, tips, rtol=1e-14)
    np.testing.assert_allclose(data.tip_rotations, frames, atol=1e-14)
    np.testing.assert_allclose(data.weights, weights, rtol=1e-14)
    assert len(data) == 5 and data.num_tubes == 2
    assert len(data.take(np.arange(2))) == 2


def test_measurement_file_errors_name_line_and_column(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("rotation_deg_1,x_mm,y_mm,z_mm,wieght\n0,1,2,3,1\n0,1,oops,3,1\n")
    with pytest.raises(cj.MeasurementFileError, match="did you mean `weight`"):
        cj.load_measurements(path)
    path.write_text("rotation_deg_1,x_mm,y_mm,z_mm\n0,1,2,3\n0,1,oops,3\n0,1\n")
    with pytest.raises(cj.MeasurementFileError) as info:
        cj.load_measurements(path)
    assert any("line 3, column `y_mm`: not a number" in p for p in info.value.problems)
    assert any("line 4: 2 values for 4 columns" in p for p in info.value.problems)
    path.write_text("rotation_deg_1,rotation_deg_3,x_mm,y_mm,z_mm,qw\n0,0,1,2,3,1\n")
    with pytest.raises(cj.MeasurementFileError) as info:
        cj.load_measurements(path)
    text = str(info.value)
    assert "rotation_deg_1..rotation_deg_2" in text and "qw, qx, qy, qz" in text


# --------------------------------------------------------------------------------------
# The command line (in this process, so that it reuses the fixture's compilations)


@pytest.fixture(scope="module")
def multistable_files(multistable, tmp_path_factory):
    out = tmp_path_factory.mktemp("calibrate")
    start = scaled_curvatures(multistable["robot"], (1.2, 0.85))
    cj.save_robot(out / "robot.toml", start, translation=multistable["translation"], name="two")
    commanded = multistable["commanded"]
    cj.save_measurements(
        out / "tips.csv",
        commanded,
        np.broadcast_to(multistable["translation"], commanded.shape),
        multistable["measured"],
        comment="synthetic, 0.1 mm noise",
    )
    return out


def test_cli_calibrate_matches_the_library(multistable, multistable_files):
    import json

    from click.testing import CliRunner

    from cannula_jax._cli import cli

    out = multistable_files
    args = [
        "calibrate",
        str(out / "robot.toml"),
        str(out / "tips.csv"),
        "--fit",
        "curvature,rotation_offset:2",
        "--holdout",
        "0.3",
        "--out",
        str(out / "fitted.toml"),
        "--plot",
        str(out / "fit.png"),
        "--json",
    ]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    record = json.loads(result.output)
    cal = multistable["cal"]
    assert record["train_points"] == PATH_TRAIN
    assert record["held_out_points"] == PATH_POINTS - PATH_TRAIN
    fitted = {p["name"]: p for p in record["parameters"]}
    for name, value, se in zip(cal.names, cal.values, cal.standard_errors):
        scale = 180 / np.pi if "rotation" in name else (1e3 if "translation" in name else 1.0)
        assert fitted[name]["fitted"] == pytest.approx(scale * value, rel=1e-6, abs=1e-9)
        assert fitted[name]["standard_error"] == pytest.approx(scale * se, rel=1e-3)
    held_out = multistable["measured"][PATH_TRAIN:] - multistable["predicted"]
    rms = 1e3 * np.sqrt(np.mean(np.sum(held_out**2, axis=1)))
    assert record["held_out_rms_mm"] == pytest.approx(rms, rel=1e-6)
    robot = cj.load_robot(out / "fitted.toml").robot
    for i in range(2):
        assert float(robot.tubes[i].precurvature.curvature) == pytest.approx(
            float(cal.robot.tubes[i].precurvature.curvature), rel=1e-9
        )
    assert (out / "fit.png").stat().st_size > 10_000
    text = (out / "fitted.toml").read_text()
    assert "# curvature:1 = " in text and "registration" in text


def test_cli_calibrate_reports_bad_input(multistable_files, tmp_path):
    from click.testing import CliRunner

    from cannula_jax._cli import cli

    out = multistable_files
    base = ["calibrate", str(out / "robot.toml")]
    result = CliRunner().invoke(
        cli, base + [str(out / "tips.csv"), "--fit", "curvture", "--out", str(tmp_path / "f")]
    )
    assert result.exit_code == 1 and "did you mean 'curvature'" in result.output
    bad = tmp_path / "bad.csv"
    bad.write_text("rotation_deg_1,x_mm,y_mm,z_mm\n0,1,2,3\n")
    result = CliRunner().invoke(cli, base + [str(bad), "--fit", "curvature", "--out", "f"])
    assert result.exit_code == 1 and "1 rotation columns" in result.output
