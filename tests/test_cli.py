"""The `cannula` command: run as a subprocess on the example files, its output checked
against the Python API in this process; error paths through click's CliRunner.

Each command is one subprocess that imports JAX and compiles. They are all started at
once (module fixture), so their compilations overlap on a multi-core machine, and each
test waits for its own.
"""

import importlib.util
import json
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import assert_close

import cannula_jax as cj
from cannula_jax._cli import cli

ROOT = pathlib.Path(__file__).parent.parent
EXAMPLES = ROOT / "examples"
SCRIPT = pathlib.Path(sys.executable).parent / "cannula"
# The installed console script (what the README's first command gives); `python -m
# cannula_jax` is the same entry point, for an environment that was not pip-installed.
CANNULA = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "cannula_jax"]
TIMEOUT_S = 900

SOLVE_ROTATION_DEG = (30.0, -20.0, 10.0)
SOLVE_TIP_FORCE_N = (0.0, 0.05, -0.02)
# A reachable target: the published tip of the test robot at its reference actuation.
IK_TARGET_MM = (0.0, -55.709, 103.004)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    commands = {
        "demo": ["demo"],
        "solve": [
            "solve",
            str(EXAMPLES / "test_robot.toml"),
            "--rotation-deg",
            ",".join(str(a) for a in SOLVE_ROTATION_DEG),
            "--json",
            "--plot",
            str(out / "solve.png"),
        ],
    }
    commands["solve_loaded"] = [
        "solve",
        str(EXAMPLES / "test_robot.toml"),
        "--rotation-deg",
        ",".join(str(a) for a in SOLVE_ROTATION_DEG),
        "--tip-force-n",
        ",".join(str(f) for f in SOLVE_TIP_FORCE_N),
        "--json",
        "--plot",
        str(out / "solve_loaded.png"),
    ]
    if hasattr(cj, "workspace"):
        commands["workspace"] = [
            "workspace",
            str(EXAMPLES / "test_robot.toml"),
            "--samples",
            "8",
            "--seed",
            "3",
            "--out",
            str(out / "ws.npz"),
            "--plot",
            str(out / "ws.png"),
        ]
    if hasattr(cj, "inverse_kinematics"):
        commands["ik"] = [
            "ik",
            str(EXAMPLES / "test_robot.toml"),
            "--target-mm",
            ",".join(str(v) for v in IK_TARGET_MM),
            "--json",
        ]
    processes = {
        name: subprocess.Popen(
            CANNULA + args,
            cwd=out,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, args in commands.items()
    }
    finished = {}

    def result(name):
        if name not in processes:
            pytest.skip(f"cannula_jax has no `{name}` yet")
        if name not in finished:
            stdout, stderr = processes[name].communicate(timeout=TIMEOUT_S)
            finished[name] = (processes[name].returncode, stdout, stderr)
        return finished[name]

    result.out = out
    result.commands = commands
    yield result
    for name, process in processes.items():
        if name not in finished:  # a test was deselected or failed early
            if process.poll() is None:
                process.kill()
            process.communicate()  # reaps it and closes its pipes


def ok(result):
    code, stdout, stderr = result
    assert code == 0, f"exit status {code}\nstdout:\n{stdout}\nstderr:\n{stderr}"
    assert "Traceback" not in stderr, stderr
    return stdout, stderr


def assert_png(path):
    data = pathlib.Path(path).read_bytes()
    assert data.startswith(b"\x89PNG") and len(data) > 5000


@pytest.mark.slow  # ~50 s; `.ci/run` runs `cannula demo`, test_paper checks the Fig. 3 numbers
def test_demo_prints_fig3_and_saves_a_picture(runs):
    stdout, _ = ok(runs("demo"))
    # The paper prints -0.36, -0.16, 0.52 N m; the four digits are the independent
    # computation, the tip too.
    torques = [float(line.split()[2]) for line in stdout.splitlines() if re.match(r"\s+\d\s", line)]
    assert_close("base torques (N m)", torques, [-0.3589, -0.1598, 0.5187], atol=1.5e-4)
    tip = re.search(r"x = (\S+), y = (\S+), z = (\S+)", stdout).groups()
    assert_close("tip (mm)", [float(v) for v in tip], [31.897, -41.713, 76.601], atol=1.5e-3)
    assert_png(runs.out / "cannula_demo.png")


def test_solve_json_matches_the_python_api(runs, test_robot):
    stdout, _ = ok(runs("solve"))
    record = json.loads(stdout)
    rotation = np.deg2rad(SOLVE_ROTATION_DEG)
    translation = cj.examples.TEST_ROBOT_TRANSLATION
    # The robot built in Python (cj.examples), not from the file, at the CLI's steps.
    integrator = cj.FixedSteps(steps=record["steps_per_section"])
    sol = cj.solve(test_robot, rotation, translation, integrator=integrator)
    assert record["converged"] is True and record["result"] == sol.message
    assert record["tube_names"] == ["inner", "middle", "outer"]
    assert_close("rotation_deg", record["rotation_deg"], SOLVE_ROTATION_DEG, atol=1e-12)
    assert_close("translation_mm", record["translation_mm"], 1e3 * translation, atol=1e-12)
    assert_close("tip_position_mm", record["tip_position_mm"], 1e3 * sol.tip_position, atol=1e-9)
    assert_close("tip_rotation", record["tip_rotation"], sol.tip_rotation, atol=1e-12)
    assert_close("base_torque_Nm", record["base_torque_Nm"], sol.base_torque, atol=1e-12)
    assert_close("energy_J", record["energy_J"], sol.energy, atol=1e-14)
    assert record["stable"] == bool(sol.stable)
    assert_close("stability_margin", record["stability_margin"], sol.stability_margin, atol=1e-9)
    # and the finer grid changes nothing that the default resolves (tip within 1 um).
    default = cj.solve(test_robot, rotation, translation)
    assert_close(
        "tip vs default (mm)", record["tip_position_mm"], 1e3 * default.tip_position, atol=1e-3
    )
    assert_png(runs.out / "solve.png")


def test_solve_with_a_tip_force_matches_the_python_api(runs, test_robot):
    stdout, _ = ok(runs("solve_loaded"))
    record = json.loads(stdout)
    force = np.asarray(SOLVE_TIP_FORCE_N)
    integrator = cj.FixedSteps(steps=record["steps_per_section"])
    sol = cj.solve(
        test_robot,
        np.deg2rad(SOLVE_ROTATION_DEG),
        cj.examples.TEST_ROBOT_TRANSLATION,
        tip_force=force,
        integrator=integrator,
    )
    assert_close("tip_position_mm", record["tip_position_mm"], 1e3 * sol.tip_position, atol=1e-9)
    assert_close("tip_force_N", record["tip_force_N"], force, atol=0)
    # Without weight, the base reacts exactly the tip force.
    assert_close("base_force_N", record["base_force_N"], force, atol=1e-15)
    assert_png(runs.out / "solve_loaded.png")


def test_second_solve_gives_the_same_json_from_the_cache(runs):
    # The fixture's call stored the exported program and its executable (tests/conftest.py
    # points the cache at .pytest_cache); this one runs the executable, and prints exactly
    # the same record.
    first = json.loads(ok(runs("solve"))[0])
    cache = os.environ.get("CANNULA_JAX_CACHE_DIR")
    stored = {}
    if cache and importlib.util.find_spec("flatbuffers") is not None:
        stored = {p: p.stat().st_mtime_ns for p in pathlib.Path(cache).glob("compiled/cli-solve-*")}
        assert stored, "the first call should have stored its executable"
    run = subprocess.run(
        CANNULA + runs.commands["solve"],
        cwd=runs.out,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    second = json.loads(ok((run.returncode, run.stdout, run.stderr))[0])
    assert second == first
    if stored:
        assert list((pathlib.Path(cache) / "exported").glob("cli-solve-*.jaxexport"))
        # Loaded and run as it was: an executable that failed to load would be replaced.
        assert {p: p.stat().st_mtime_ns for p in stored} == stored


def test_workspace_npz_matches_the_python_api(runs, test_robot):
    _, stderr = ok(runs("workspace"))
    assert "8/8" in stderr  # the progress bar
    data = np.load(runs.out / "ws.npz")
    assert data["rotation"].shape == (8, 3) and data["translation"].shape == (8, 3)
    assert data["tip_position"].shape == (8, 3) and data["tip_rotation"].shape == (8, 3, 3)
    assert data["converged"].shape == (8,) and data["stable"].shape == (8,)
    assert list(data["tube_names"]) == ["inner", "middle", "outer"]
    assert data["converged"].all()
    for k in (0, 5):  # solved again here, one at a time
        sol = cj.solve(test_robot, data["rotation"][k], data["translation"][k])
        assert_close(f"tip_position[{k}]", data["tip_position"][k], sol.tip_position, atol=1e-9)
    assert_png(runs.out / "ws.png")


def test_ik_reaches_a_reachable_target(runs, test_robot):
    stdout, _ = ok(runs("ik"))
    record = json.loads(stdout)
    target = 1e-3 * np.array(IK_TARGET_MM)
    assert record["success"] is True, record["status"]
    assert_close("target_mm", record["target_mm"], IK_TARGET_MM, atol=1e-12)
    # Solve at the actuation the command found: the tip is within its 0.1 mm tolerance.
    sol = cj.solve(
        test_robot, np.deg2rad(record["rotation_deg"]), 1e-3 * np.array(record["translation_mm"])
    )
    assert np.linalg.norm(1e3 * (sol.tip_position - target)) < 0.1
    assert_close("tip_position_mm", record["tip_position_mm"], 1e3 * sol.tip_position, atol=1e-6)


# -- in process (no compilation): help, and the error paths -----------------------------


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.mark.parametrize("command", [[], ["demo"], ["solve"], ["workspace"], ["ik"], ["sweep"]])
def test_help_everywhere(command):
    result = invoke(*command, "--help")
    assert result.exit_code == 0 and "Usage:" in result.output, result.output


def assert_clean_error(result, status, *fragments):
    assert result.exit_code == status, result.output
    assert not isinstance(result.exception, Exception) or isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in result.output, (fragment, result.output)


def test_malformed_toml_exits_with_the_file_and_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[[tube]]\nouter_diameter_mm = 0.9\nlength_mm = = 3\n")
    assert_clean_error(
        invoke("solve", path), 1, "Error: ", "broken.toml", "not valid TOML", "line 3"
    )


def test_bad_field_exits_naming_tube_and_field(tmp_path):
    text = (EXAMPLES / "test_robot.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("inner_diameter_mm = 0.97", "inner_diameter_mm = -0.97"))
    assert_clean_error(
        invoke("solve", path), 1, "bad.toml", 'tube 2 ("middle")', "`inner_diameter_mm`", ">= 0"
    )


def test_bad_nesting_exits_naming_both_tubes(tmp_path):
    text = (EXAMPLES / "test_robot.toml").read_text()
    path = tmp_path / "nesting.toml"
    path.write_text(text.replace("outer_diameter_mm = 1.10", "outer_diameter_mm = 1.25"))
    assert_clean_error(
        invoke("solve", path),
        1,
        "nesting.toml",
        'tube 2 ("middle")',
        'tube 3 ("outer")',
        "`outer_diameter_mm` = 1.25",
        "idealised_nesting",
    )


def test_bad_options_exit_with_usage_errors():
    example = EXAMPLES / "test_robot.toml"
    assert_clean_error(
        invoke("solve", example, "--rotation-deg", "1,2"), 2, "--rotation-deg", "expected 3 values"
    )
    assert_clean_error(invoke("solve", example, "--rotation-deg", "a,b,c"), 2, "comma-separated")
    assert_clean_error(
        invoke("solve", example, "--translation-mm", "-10,-20,-30"),
        1,
        "invalid actuation",
        "must be <= that of tube 2",
    )
    assert_clean_error(invoke("solve", ROOT / "no-such-file.toml"), 2, "does not exist")
