"""Quasi-random sampling of valid actuations, chunked and sharded workspace solves."""

import json
import os
import pathlib
import subprocess
import sys
import warnings

import numpy as np
import pytest
from helpers import assert_close

import cannula_jax as cj
from cannula_jax._robot import actuation_violations
from cannula_jax._sampling import MAX_DIMENSIONS, halton, sobol

qmc = pytest.importorskip("scipy.stats.qmc")


def test_sobol_points_are_scipys_unscrambled_sobol_sequence():
    for d in (1, 4, 7, MAX_DIMENSIONS):
        np.testing.assert_array_equal(sobol(0, 1024, d), qmc.Sobol(d, scramble=False).random(1024))
    # Continuing the sequence from an offset gives the same points.
    np.testing.assert_array_equal(
        sobol(1000, 24, 5), qmc.Sobol(5, scramble=False).random(1024)[1000:]
    )


def test_halton_points_are_scipys_unscrambled_halton_sequence():
    np.testing.assert_allclose(
        halton(0, 500, 7), qmc.Halton(7, scramble=False).random(500), atol=1e-15
    )


@pytest.mark.parametrize("method", ["sobol", "halton", "uniform"])
def test_samples_are_valid_actuations_within_the_limits(test_robot, method):
    limits = np.array([[-0.2, -0.1], [-0.2, 0.0], [-0.2, 0.0]])
    rot_limits = np.array([[-1.0, 1.0], [0.0, 2.0], [-np.pi, np.pi]])
    rotation, translation = cj.sample_actuations(
        test_robot,
        500,
        seed=3,
        method=method,
        rotation_limits=rot_limits,
        translation_limits=limits,
    )
    assert rotation.shape == translation.shape == (500, 3)
    for k in range(500):
        assert not actuation_violations(test_robot, rotation[k], translation[k])
    assert np.all(translation >= limits[:, 0]) and np.all(translation <= limits[:, 1])
    assert np.all(rotation >= rot_limits[:, 0]) and np.all(rotation <= rot_limits[:, 1])


def test_samples_are_uniform_over_the_valid_set_even_where_limits_cut_it(test_robot):
    # Independent reference: pseudo-random points in a box, kept if valid (plain rejection).
    limits = np.array([[-0.2, -0.1], [-0.2, 0.0], [-0.2, 0.0]])
    rng = np.random.default_rng(0)
    box = rng.uniform(limits[:, 0], limits[:, 1], size=(400_000, 3))
    lengths = np.asarray(test_robot.lengths)
    tips = box + lengths
    valid = (
        (box[:, 0] <= box[:, 1])
        & (box[:, 1] <= box[:, 2])
        & (tips[:, 0] >= tips[:, 1])
        & (tips[:, 1] >= tips[:, 2])
        & (tips[:, 2] >= 0)
    )
    reference = box[valid]
    _, translation = cj.sample_actuations(test_robot, 20_000, seed=1, translation_limits=limits)
    standard_error = reference.std(axis=0) / np.sqrt(translation.shape[0])
    assert np.all(np.abs(translation.mean(axis=0) - reference.mean(axis=0)) < 4 * standard_error)
    np.testing.assert_allclose(translation.std(axis=0), reference.std(axis=0), rtol=0.03)


def test_impossible_limits_are_rejected_with_a_message(test_robot):
    with pytest.raises(ValueError, match="translation_limits"):
        cj.sample_actuations(test_robot, 4, translation_limits=[[-0.2, -0.19], [0, 0], [0, 0]])
    with pytest.raises(ValueError, match="shape"):
        cj.sample_actuations(test_robot, 4, rotation_limits=[[0, 1]])
    with pytest.raises(ValueError, match="method"):
        cj.sample_actuations(test_robot, 4, method="lhs")


WORKSPACE_ARGS = dict(n_samples=24, chunk_size=16, seed=5, progress=False, branch="nearest")


@pytest.fixture(scope="module")
def small_workspace(test_robot):
    return cj.workspace(test_robot, **WORKSPACE_ARGS)


def test_workspace_matches_single_solves(test_robot, small_workspace):
    w = small_workspace
    assert w.tip_position.shape == (24, 3) and w.tip_rotation.shape == (24, 3, 3)
    assert w.rotation.shape == w.translation.shape == w.base_torque.shape == (24, 3)
    rotation, translation = cj.sample_actuations(test_robot, 24, seed=5)
    assert_close("rotation", w.rotation, rotation, atol=0)
    compared = 0
    for k in range(24):
        with warnings.catch_warnings():
            # Some samples are unstable on the "nearest" branch; that is compared, not an error.
            warnings.simplefilter("ignore", cj.UnstableEquilibriumWarning)
            one = cj.solve(test_robot, rotation[k], translation[k], throw=False, branch="nearest")
        # Newton iterations that wander for many steps amplify rounding differences between
        # the batched and the single program; elements that converge quickly must agree.
        if int(one.num_steps) <= 10 and int(w.num_steps[k]) <= 10:
            compared += 1
            assert bool(w.converged[k]) == bool(one.converged)
            assert bool(w.stable[k]) == bool(one.stable)
            assert_close("tip_position", w.tip_position[k], one.tip_position, atol=1e-10)
            assert_close("base_torque", w.base_torque[k], one.base_torque, atol=1e-10)
    assert compared >= 18


def test_bad_elements_are_flagged_and_the_others_unchanged(test_robot):
    # 16 samples in chunks of 16: the program compiled for the fixture's chunks serves.
    rotation, translation = cj.sample_actuations(test_robot, 16, seed=11)
    good = cj.solve_many(
        test_robot, rotation, translation, chunk_size=16, progress=False, branch="nearest"
    )
    bad_rotation, bad_translation = rotation.copy(), translation.copy()
    bad_translation[1] = [-0.05, -0.10, -0.08]  # tube 1's base in front of tube 2's
    bad_rotation[4, 2] = np.nan
    out = cj.solve_many(
        test_robot, bad_rotation, bad_translation, chunk_size=16, progress=False, branch="nearest"
    )
    invalid = int(cj.RESULTS.invalid_actuation._value)
    assert out["result"][1] == invalid and out["result"][4] == invalid
    assert not out["converged"][1] and not out["converged"][4]
    assert np.all(np.isnan(out["tip_position"][[1, 4]]))
    for k in sorted(set(range(16)) - {1, 4}):
        assert out["converged"][k] == good["converged"][k]
        assert_close("tip_position", out["tip_position"][k], good["tip_position"][k], atol=0)


def test_workspace_save_round_trip(small_workspace, tmp_path):
    path = tmp_path / "ws.npz"
    small_workspace.save(path)
    data = np.load(path)
    assert_close("tip_position", data["tip_position"], small_workspace.tip_position, atol=0)
    assert data["stable"].dtype == bool


SHARDED_SCRIPT = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import cannula_jax as cj
from cannula_jax._workspace import _mesh, _put
assert len(jax.devices()) == 2, jax.devices()
spec = jax.sharding.NamedSharding(_mesh(jax.devices()), jax.sharding.PartitionSpec("batch"))
assert len(_put(np.zeros((4, 3)), spec).sharding.device_set) == 2
args = json.loads(sys.argv[1])
w = cj.workspace(cj.examples.three_tube_test_robot(), **args)
np.savez(sys.argv[2], **{k: np.asarray(getattr(w, k)) for k in
         ("tip_position", "converged", "stable", "num_steps", "result")})
"""


def test_sharded_over_two_devices_equals_unsharded(small_workspace, tmp_path):
    # The main process has one CPU device; a subprocess gets two and shards every chunk.
    out = tmp_path / "sharded.npz"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    root = pathlib.Path(__file__).parent.parent
    subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT, json.dumps(WORKSPACE_ARGS), str(out)],
        check=True,
        env=env,
        cwd=root,
        timeout=600,
    )
    sharded = np.load(out)
    w = small_workspace
    quick = (np.asarray(w.num_steps) <= 10) & (sharded["num_steps"] <= 10)
    assert quick.sum() >= 18
    np.testing.assert_array_equal(sharded["converged"][quick], np.asarray(w.converged)[quick])
    np.testing.assert_array_equal(sharded["stable"][quick], np.asarray(w.stable)[quick])
    np.testing.assert_allclose(
        sharded["tip_position"][quick], np.asarray(w.tip_position)[quick], atol=1e-10
    )
