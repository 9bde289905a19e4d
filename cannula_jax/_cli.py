"""The `cannula` command: solve, plot and sample robots described in TOML files.

`cannula --help` lists the commands; each has its own `--help`. The command runs JAX in
float64 (it sets `jax_enable_x64` before building anything; the library itself never does).
User errors end with a message and a non-zero exit status, never a traceback:

- 1: a bad robot file or an actuation that breaks a constraint (`click.ClickException`);
- 2: a malformed command line (click's usage errors);
- 3: the solver found no equilibrium (`solve`), the target was not reached (`ik`), or the
  fit did not converge (`calibrate`).

It turns on the compilation cache (`cannula_jax._cache`: JAX's persistent cache, and the
`solve` program exported and compiled once per robot structure and machine), so a second
call loads an executable instead of tracing and compiling; `--no-cache` or
`CANNULA_JAX_CACHE=0` turns it off.
"""

import contextlib
import dataclasses
import json
import math
import pathlib
import sys
import warnings

import click
import numpy as np

DEMO_PICTURE = "cannula_demo.png"
#: Exit status when no equilibrium was found or an IK target was not reached.
NOT_FOUND = 3
#: Fixed integrator steps per section the CLI uses at least (see `_integrator`).
STEPS = 32


# --------------------------------------------------------------------------------------
# Small helpers


def _enable_x64() -> None:
    import os

    # One XLA device per core, so that `cannula workspace` (`solve_batch`) runs on every
    # core of a CPU host. XLA reads the flag when its backend starts, which is after this
    # (nothing has been computed yet); a flag the user set is left alone.
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        count = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
        os.environ["XLA_FLAGS"] = f"{flags} {count}".strip()
    import jax

    jax.config.update("jax_enable_x64", True)


def _use_agg() -> None:
    # The CLI only writes files; never open a window (and work without a display).
    import matplotlib

    matplotlib.use("Agg")


def _parse_floats(ctx, param, value):
    """`--x 1,2,3` (commas and/or spaces) to a tuple of floats."""
    if value is None:
        return None
    parts = [p for p in value.replace(",", " ").split() if p]
    try:
        numbers = tuple(float(p) for p in parts)
    except ValueError:
        raise click.BadParameter(
            f"expected comma-separated numbers such as 0,90,-45; got {value!r}."
        ) from None
    if not numbers or not all(math.isfinite(x) for x in numbers):
        raise click.BadParameter(f"expected finite numbers; got {value!r}.")
    return numbers


def _per_tube(values, n: int, option: str, names) -> np.ndarray:
    if len(values) != n:
        raise click.BadParameter(
            f"expected {n} values, one per tube, innermost first ({', '.join(names)}); "
            f"got {len(values)}.",
            param_hint=option,
        )
    return np.asarray(values, dtype=float)


def _load(path):
    from ._robot_file import RobotFileError, load_robot

    try:
        return load_robot(path)
    except RobotFileError as error:
        raise click.ClickException(str(error)) from None
    except OSError as error:
        raise click.ClickException(f"{path}: cannot read the robot file: {error}.") from None


def _actuation(robot_file, rotation_deg, translation_mm):
    n = robot_file.robot.num_tubes
    names = robot_file.tube_names
    rotation = robot_file.rotation
    translation = robot_file.translation
    if rotation_deg is not None:
        rotation = np.deg2rad(_per_tube(rotation_deg, n, "--rotation-deg", names))
    if translation_mm is not None:
        translation = 1e-3 * _per_tube(translation_mm, n, "--translation-mm", names)
    from ._robot import actuation_violations

    problems = actuation_violations(robot_file.robot, rotation, translation)
    if problems:
        raise click.ClickException(
            f"invalid actuation (translation_mm = {(1e3 * translation).tolist()}): "
            + " ".join(problems)
        )
    return rotation, translation


def _load_options(command):
    """`--tip-force-n`, `--tip-moment-nm` and `--gravity`, world frame (default: the
    file's `[load]`)."""
    for name, unit, what in (
        ("--gravity", "m/s^2", "gravity (every tube needs `density_kg_m3`)"),
        ("--tip-moment-nm", "N m", "tip moment on the innermost tube's tip"),
        ("--tip-force-n", "N", "tip force on the innermost tube's tip"),
    ):
        command = click.option(
            name,
            callback=_parse_floats,
            metavar="X,Y,Z",
            help=f"World-frame {what}, {unit} (default: the file's [load]).",
        )(command)
    return command


def _loads(robot_file, tip_force_n, tip_moment_nm, gravity) -> dict:
    """The loads for the library: the file's `[load]`, overridden by the options."""
    loads = dict(robot_file.loads)
    for name, value, option in (
        ("tip_force", tip_force_n, "--tip-force-n"),
        ("tip_moment", tip_moment_nm, "--tip-moment-nm"),
        ("gravity", gravity, "--gravity"),
    ):
        if value is None:
            continue
        if len(value) != 3:
            raise click.BadParameter(
                f"expected 3 numbers X,Y,Z (world frame); got {len(value)}.", param_hint=option
            )
        loads[name] = np.asarray(value, dtype=float)
    return loads


@contextlib.contextmanager
def _user_errors(what: str):
    """Turn the library's input errors into a clean CLI message."""
    try:
        yield
    except ValueError as error:
        raise click.ClickException(f"{what}: {error}") from None


@contextlib.contextmanager
def _quiet_stability_warning():
    # The CLI reports stability itself (`stable` in the table and the JSON).
    from . import _solution

    category = getattr(_solution, "UnstableEquilibriumWarning", None)
    with warnings.catch_warnings():
        if category is not None:
            warnings.simplefilter("ignore", category)
        yield


def _jsonable(value):
    """NumPy/JAX values to JSON: lists, floats, and null for NaN (not valid JSON)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, str | bool | int) or value is None:
        return value
    array = np.asarray(value)
    if array.dtype == bool:
        return array.tolist()
    if np.issubdtype(array.dtype, np.integer):
        return array.tolist()
    if array.ndim == 0:
        x = float(array)
        return x if math.isfinite(x) else None
    return [_jsonable(v) for v in array]


def _stability(solution) -> dict:
    """`stable` and `stability_margin` where the Solution has them (the stability issue)."""
    out = {}
    for key in ("stable", "stability_margin"):
        if hasattr(solution, key):
            value = np.asarray(getattr(solution, key))
            out[key] = bool(value) if key == "stable" else float(value)
    return out


def _solution_record(robot_file, rotation, translation, solution, backbone: bool) -> dict:
    record = {
        "robot": robot_file.name,
        "file": None if robot_file.path is None else str(robot_file.path),
        "tube_names": list(robot_file.tube_names),
        "rotation_deg": np.rad2deg(rotation),
        "translation_mm": 1e3 * np.asarray(translation),
        "converged": bool(np.asarray(solution.converged)),
        "result": solution.message,
        "newton_steps": int(np.asarray(solution.num_steps)),
        "tip_position_mm": 1e3 * np.asarray(solution.tip_position),
        "tip_rotation": np.asarray(solution.tip_rotation),
        "base_torque_Nm": np.asarray(solution.base_torque),
        "energy_J": np.asarray(solution.energy),
        **_stability(solution),
    }
    if backbone:
        record["s_mm"] = 1e3 * np.asarray(solution.s)
        record["position_mm"] = 1e3 * np.asarray(solution.position)
        record["twist_deg"] = np.rad2deg(np.asarray(solution.twist))
        record["present"] = np.asarray(solution.present)
    return _jsonable(record)


def _print_solution(record: dict) -> None:
    title = record["robot"] or "robot"
    if record["file"]:
        title += f"  ({record['file']})"
    click.echo(title)
    status = (
        f"converged ({record['newton_steps']} Newton steps)"
        if record["converged"]
        else f"NOT converged: {record['result']}"
    )
    if "stable" in record and record["converged"]:
        kind = "stable" if record["stable"] else "UNSTABLE (the robot would not stay here)"
        status += f"; {kind} equilibrium, stability margin {record['stability_margin']:.4g}"
    click.echo(status)
    if not record["converged"]:
        return
    x, y, z = record["tip_position_mm"]
    click.echo(f"tip position (mm): x = {x:.3f}, y = {y:.3f}, z = {z:.3f}")
    click.echo("tip frame (columns: body x, y, z in world coordinates):")
    for row in record["tip_rotation"]:
        click.echo("   " + "  ".join(f"{v:+.5f}" for v in row))
    width = max(4, *(len(n) for n in record["tube_names"]))
    click.echo(f"{'tube':<{width}}  rotation (deg)  translation (mm)  base torque (N m)")
    for name, a, b, m in zip(
        record["tube_names"],
        record["rotation_deg"],
        record["translation_mm"],
        record["base_torque_Nm"],
    ):
        click.echo(f"{name:<{width}}  {a:>14.2f}  {b:>16.2f}  {m:>17.5f}")
    click.echo(f"elastic energy: {record['energy_J']:.6g} J")
    if "tip_force_N" in record:
        vector = lambda v: "(" + ", ".join(f"{c:.4g}" for c in v) + ")"  # noqa: E731
        click.echo(
            f"loads (world): tip force {vector(record['tip_force_N'])} N, tip moment "
            f"{vector(record['tip_moment_Nm'])} N m, gravity {vector(record['gravity_m_s2'])} "
            "m/s^2"
        )
        click.echo(
            f"base reaction: force {vector(record['base_force_N'])} N, moment "
            f"{vector(record['base_moment_Nm'])} N m; work of the loads {record['work_J']:.4g} J"
        )


def _integrator(robot, steps: int):
    """The CLI's integrator: at least `steps` fixed steps per section.

    A single solve costs milliseconds whatever the step count, so the CLI spends them on
    a smooth backbone (for the picture and `--backbone`) and a tighter result than the
    library's default; compile time does not depend on the step count.
    """
    from ._integrator import FixedSteps, static_substeps

    rule = FixedSteps()
    # `static_substeps` evaluates the rule in NumPy: each eager JAX operation would be a
    # program of its own to trace and fetch from the cache (14 of them, on every call).
    substeps = static_substeps(rule, robot)
    if substeps is None:  # not known before tracing (cannot happen for a robot file's tubes)
        substeps = int(rule.substeps(robot))
    return FixedSteps(steps=max(rule.points_per_section * substeps, steps))


# The fields of a Solution that the CLI reads (record, table, pictures).
_SOLVE_FIELDS = (
    "converged",
    "num_steps",
    "tip_position",
    "tip_rotation",
    "base_torque",
    "energy",
    "stable",
    "stability_margin",
    "s",
    "position",
    "twist",
    "present",
    "base_force",
    "base_moment",
    "work",
)


class _Solved:
    """The fields of a Solution that the CLI reads, as computed by a cached program."""

    def __init__(self, arrays: dict):
        import jax

        from ._solution import RESULTS

        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        # `result` comes back as the code of its RESULTS item: rebuild the item.
        item = jax.tree.structure(RESULTS.successful)
        self.result = item.unflatten([arrays.pop("result")])
        self.__dict__.update(arrays)

    @property
    def message(self) -> str:
        from ._solution import RESULTS

        return RESULTS[self.result]


def _cli_solve(robot, rotation, translation, integrator, cache, loads=None):
    """`solve(robot, rotation, translation, integrator=integrator, throw=False, **loads)` for
    the CLI.

    With the cache on (`cache` is its folder), through a program that `jax.export` traced
    once for this robot structure and these options and stored there with its compiled
    executable: a second process loads the executable instead of tracing `solve`. The
    program returns the fields the CLI reads (`_SOLVE_FIELDS`, where the Solution has
    them). If anything about it fails, the ordinary solve runs.
    """
    from ._solve import solve

    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    loads = {k: np.asarray(v, dtype=float) for k, v in (loads or {}).items()}
    if cache is not None:
        import equinox as eqx
        import jax

        from ._cache import call_exported

        dynamic, static = eqx.partition(robot, eqx.is_array)
        leaves, treedef = jax.tree.flatten(dynamic)

        def fields(leaves, rotation, translation, loads):
            robot = eqx.combine(jax.tree.unflatten(treedef, leaves), static)
            solution = solve(
                robot, rotation, translation, integrator=integrator, throw=False, **loads
            )
            out = {k: getattr(solution, k) for k in _SOLVE_FIELDS if hasattr(solution, k)}
            out["result"] = jax.tree.leaves(solution.result)[0]
            return out

        arrays = call_exported(
            fields,
            (tuple(leaves), rotation, translation, loads),
            name="cli-solve",
            static=(static, str(treedef), integrator, _SOLVE_FIELDS, tuple(sorted(loads))),
            root=cache,
        )
        if arrays is not None:
            return _Solved(arrays)
    return solve(robot, rotation, translation, integrator=integrator, throw=False, **loads)


def _save_solution_picture(solution, names, title, path, tip_force=None) -> None:
    _use_agg()
    import matplotlib.pyplot as plt

    from ._plot import plot_backbone, plot_twist

    fig = plt.figure(figsize=(11, 5))
    arrow = {} if tip_force is None else dict(tip_force=tip_force)
    plot_backbone(solution, fig.add_subplot(1, 2, 1, projection="3d"), tube_names=names, **arrow)
    plot_twist(solution, fig.add_subplot(1, 2, 2), tube_names=names, title="twist angles")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _echo_json(record) -> None:
    click.echo(json.dumps(record, indent=2, allow_nan=False))


# --------------------------------------------------------------------------------------
# Commands


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cannula_jax", prog_name="cannula")
@click.option(
    "--no-cache",
    is_flag=True,
    help="Do not use the compilation cache (neither read nor write it).",
)
@click.pass_context
def cli(ctx, no_cache):
    """Equilibrium shapes of concentric-tube robots (cannula_jax).

    Describe a robot in a TOML file (see examples/*.toml and the README's "Robot files"),
    then solve it, plot it, sample its workspace or aim its tip. Lengths are in mm and
    angles in degrees on the command line; tubes are listed innermost first.

    \b
    cannula demo                             the paper's Fig. 3 case, with a picture
    cannula solve ROBOT.toml --plot s.png    shape, tip and torques of your robot
    cannula workspace ROBOT.toml --samples 2000 --out ws.npz --plot ws.png
    cannula ik ROBOT.toml --target-mm 10,-40,120
    cannula calibrate ROBOT.toml tips.csv --fit curvature --out fitted.toml

    Compiled programs are cached in ~/.cache/cannula_jax (CANNULA_JAX_CACHE_DIR moves it,
    CANNULA_JAX_CACHE=0 or --no-cache turns it off), so a second call starts in seconds.
    """
    _enable_x64()
    cache = None
    if not no_cache:
        from ._cache import enable_compilation_cache

        cache = enable_compilation_cache()
    ctx.obj = {"cache": cache}


@cli.command(short_help="The paper's Fig. 3 case: tip, base torques and a picture.")
@click.option(
    "--plot",
    "plot",
    type=click.Path(dir_okay=False, writable=True),
    default=DEMO_PICTURE,
    show_default=True,
    help="Where to save the picture (backbone and twist angles, PNG).",
)
@click.option("--no-plot", is_flag=True, help="Do not save a picture.")
def demo(plot, no_plot):
    """Solve the paper's Fig. 3 case and save a picture.

    Rucker & Webster (2009): three identical quarter-circle tubes (OD 2 mm, ID 1 mm,
    100 mm, E = 50 GPa) rotated to 90, 60 and -45 deg. The paper prints base torques
    of -0.36, -0.16 and 0.52 N m.
    """
    from . import examples
    from ._solve import solve

    robot = examples.paper_robot()
    rotation = np.asarray(examples.PAPER_FIG3_ROTATION)
    integrator = _integrator(robot, STEPS)
    cache = click.get_current_context().obj["cache"]
    with _quiet_stability_warning():
        solution = _cli_solve(robot, rotation, np.zeros(robot.num_tubes), integrator, cache)
        if not bool(solution.converged):  # raise the solver's own error
            solution = solve(robot, rotation, integrator=integrator)
    click.echo("Rucker & Webster (2009), Fig. 3: three quarter-circle tubes at 90, 60, -45 deg")
    click.echo(f"converged ({int(np.asarray(solution.num_steps))} Newton steps)")
    tip = 1e3 * np.asarray(solution.tip_position)
    click.echo(f"tip position (mm): x = {tip[0]:.3f}, y = {tip[1]:.3f}, z = {tip[2]:.3f}")
    click.echo("tube  rotation (deg)  base torque (N m)   paper")
    for i, (a, m, p) in enumerate(
        zip(np.rad2deg(rotation), np.asarray(solution.base_torque), (-0.36, -0.16, 0.52))
    ):
        click.echo(f"{i + 1:>4}  {a:>14.1f}  {m:>17.4f}  {p:>6.2f}")
    click.echo(f"elastic energy: {float(np.asarray(solution.energy)):.6f} J")
    if not no_plot:
        _save_solution_picture(solution, None, "Rucker & Webster (2009), Figs. 3 and 4", plot)
        click.echo(f"picture saved to {plot}")


_ROBOT = click.argument(
    "robot_file", metavar="ROBOT.toml", type=click.Path(exists=True, dir_okay=False)
)


@cli.command()
@_ROBOT
@click.option(
    "--rotation-deg",
    callback=_parse_floats,
    metavar="A1,A2,...",
    help="Base rotations, deg, innermost first (default: the file's [actuation]).",
)
@click.option(
    "--translation-mm",
    callback=_parse_floats,
    metavar="B1,B2,...",
    help="Translations beta_i <= 0, mm, innermost first (default: the file's [actuation]).",
)
@click.option(
    "--steps",
    type=click.IntRange(min=1),
    default=STEPS,
    show_default=True,
    help="Integrator steps per section, at least (more: a smoother backbone).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option(
    "--backbone", is_flag=True, help="With --json: also the backbone s, p(s) and psi_i(s)."
)
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, writable=True),
    help="Save a picture (3D backbone and twist angles) to this PNG file.",
)
@_load_options
def solve(
    robot_file,
    rotation_deg,
    translation_mm,
    steps,
    as_json,
    backbone,
    plot,
    tip_force_n,
    tip_moment_nm,
    gravity,
):
    """Solve for the shape of the robot in ROBOT.toml.

    Prints the tip position and frame, the base torques, the elastic energy and whether
    the equilibrium is stable. For example:

    \b
    cannula solve examples/test_robot.toml --translation-mm -120,-100,-80 --json

    Exit status: 0 when an equilibrium was found, 1 for an invalid file or actuation,
    2 for a malformed command line, 3 when the solver found no equilibrium.
    """
    robot_file = _load(robot_file)
    rotation, translation = _actuation(robot_file, rotation_deg, translation_mm)
    loads = _loads(robot_file, tip_force_n, tip_moment_nm, gravity)
    cache = click.get_current_context().obj["cache"]
    with _user_errors("invalid input"), _quiet_stability_warning():
        integrator = _integrator(robot_file.robot, steps)
        solution = _cli_solve(robot_file.robot, rotation, translation, integrator, cache, loads)
    record = _solution_record(robot_file, rotation, translation, solution, backbone)
    record["steps_per_section"] = integrator.steps
    record.update(_load_record(loads, solution))
    if as_json:
        _echo_json(record)
    else:
        _print_solution(record)
    if not record["converged"]:
        click.echo(f"Error: no equilibrium found: {record['result']}", err=True)
        click.get_current_context().exit(NOT_FOUND)
    if plot:
        title = robot_file.name or pathlib.Path(robot_file.path).stem
        names = list(robot_file.tube_names)
        _save_solution_picture(solution, names, title, plot, loads.get("tip_force"))
        if not as_json:
            click.echo(f"picture saved to {plot}")


def _load_record(loads: dict, solution) -> dict:
    """The loads given and what the base must react, for the JSON and the table."""
    if not loads:
        return {}
    record = {
        "tip_force_N": loads.get("tip_force", np.zeros(3)),
        "tip_moment_Nm": loads.get("tip_moment", np.zeros(3)),
        "gravity_m_s2": loads.get("gravity", np.zeros(3)),
        "base_force_N": np.asarray(solution.base_force),
        "base_moment_Nm": np.asarray(solution.base_moment),
        "work_J": float(np.asarray(solution.work)),
    }
    return _jsonable(record)


def _fields(obj) -> dict:
    """The array fields of a result object (an eqx.Module or dataclass), as NumPy."""
    if dataclasses.is_dataclass(obj):
        names = [f.name for f in dataclasses.fields(obj)]
    else:
        names = [k for k in vars(obj) if not k.startswith("_")]
    out = {}
    for name in names:
        value = getattr(obj, name)
        with contextlib.suppress(Exception):
            array = np.asarray(value)
            if array.dtype != object:
                out[name] = array
    return out


@cli.command()
@_ROBOT
@click.option("--samples", type=click.IntRange(min=1), required=True, help="Number of actuations.")
@click.option(
    "--out",
    type=click.Path(dir_okay=False, writable=True),
    required=True,
    help="Where to save the samples (NumPy .npz: every field of the workspace, SI units).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option(
    "--method",
    type=click.Choice(["sobol", "halton", "uniform"]),
    default="sobol",
    show_default=True,
    help="How actuations are drawn (quasi-random or uniform random).",
)
@click.option(
    "--plot", type=click.Path(dir_okay=False, writable=True), help="Save a picture (PNG)."
)
@click.option(
    "--kind",
    type=click.Choice(["scatter", "density"]),
    default="scatter",
    show_default=True,
    help="With --plot: a 3D scatter or a 2D density (x-z plane).",
)
@_load_options
def workspace(
    robot_file, samples, out, seed, method, plot, kind, tip_force_n, tip_moment_nm, gravity
):
    """Sample the workspace of the robot in ROBOT.toml.

    Draws SAMPLES actuations within the translation constraints, solves them in batches
    (with a progress bar) and saves tip positions, orientations, actuations, convergence
    and stability flags to OUT.
    """
    import cannula_jax as cj

    if not hasattr(cj, "workspace"):
        raise click.ClickException("this version of cannula_jax has no cj.workspace yet.")
    robot_file = _load(robot_file)
    loads = _loads(robot_file, tip_force_n, tip_moment_nm, gravity)
    with _user_errors("workspace"), _quiet_stability_warning():
        result = cj.workspace(
            robot_file.robot, samples, seed=seed, method=method, progress=True, **loads
        )
    arrays = _fields(result)
    arrays["tube_names"] = np.asarray(robot_file.tube_names)
    np.savez(out, **arrays)
    converged = np.asarray(result.converged).astype(bool)
    summary = f"{int(converged.sum())} of {converged.size} samples converged"
    if hasattr(result, "stable"):
        summary += f", {int(np.asarray(result.stable).astype(bool).sum())} stable"
    click.echo(summary)
    tips = 1e3 * np.asarray(result.tip_position)[converged]
    if tips.size:
        low, high = tips.min(axis=0), tips.max(axis=0)
        click.echo(
            "tip range (mm): "
            + ", ".join(f"{c} {lo:.1f} to {hi:.1f}" for c, lo, hi in zip("xyz", low, high))
        )
    click.echo(f"samples saved to {out}")
    if plot:
        _use_agg()
        import matplotlib.pyplot as plt

        from ._plot import plot_workspace

        ax = plot_workspace(result, kind=kind)
        ax.figure.savefig(plot, dpi=120)
        plt.close(ax.figure)
        click.echo(f"picture saved to {plot}")


@cli.command()
@_ROBOT
@click.option(
    "--target-mm",
    callback=_parse_floats,
    required=True,
    metavar="X,Y,Z",
    help="Target tip position, mm (world frame: z along the insertion axis).",
)
@click.option(
    "--from-file",
    is_flag=True,
    help="Start from the file's [actuation] (default: the actuation of a seed table whose "
    "tip is nearest the target).",
)
@click.option(
    "--tolerance-mm",
    type=click.FloatRange(min=0, min_open=True),
    default=0.1,
    show_default=True,
    help="Position tolerance, mm.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, writable=True),
    help="Save a picture of the final shape (PNG).",
)
@_load_options
def ik(
    robot_file,
    target_mm,
    from_file,
    tolerance_mm,
    as_json,
    plot,
    tip_force_n,
    tip_moment_nm,
    gravity,
):
    """Find an actuation that puts the tip of the robot in ROBOT.toml at a target.

    Damped least squares on the tip Jacobian, within the translation constraints, on
    stable equilibria only. An unreachable target is not an error: the command reports
    the closest point it found and exits with status 3.
    """
    import cannula_jax as cj

    if not hasattr(cj, "inverse_kinematics"):
        raise click.ClickException("this version of cannula_jax has no cj.inverse_kinematics yet.")
    if len(target_mm) != 3:
        raise click.BadParameter(
            f"expected 3 numbers X,Y,Z; got {len(target_mm)}.", param_hint="--target-mm"
        )
    robot_file = _load(robot_file)
    loads = _loads(robot_file, tip_force_n, tip_moment_nm, gravity)
    target = 1e-3 * np.asarray(target_mm)
    start = (robot_file.rotation, robot_file.translation) if from_file else None
    with _user_errors("inverse kinematics"), _quiet_stability_warning():
        result = cj.inverse_kinematics(
            robot_file.robot,
            target,
            initial_actuation=start,
            tolerance=1e-3 * tolerance_mm,
            **loads,
        )
    record = _ik_record(robot_file, target, result)
    if as_json:
        _echo_json(record)
    else:
        _print_ik(record)
    solution = getattr(result, "solution", None)
    if plot and solution is not None and bool(np.asarray(solution.converged)):
        title = f"target ({', '.join(f'{v:g}' for v in target_mm)}) mm"
        from ._solve import solve as solve_

        robot = robot_file.robot
        with _quiet_stability_warning():  # the same equilibrium, on the CLI's finer grid
            fine = solve_(
                robot,
                result.rotation,
                result.translation,
                initial_guess=solution,
                integrator=_integrator(robot, STEPS),
                throw=False,
                **loads,
            )
        picture = fine if bool(np.asarray(fine.converged)) else solution
        _save_solution_picture(
            picture, list(robot_file.tube_names), title, plot, loads.get("tip_force")
        )
        if not as_json:
            click.echo(f"picture saved to {plot}")
    if not record["success"]:
        click.get_current_context().exit(NOT_FOUND)


def _ik_record(robot_file, target, result) -> dict:
    def get(*names):
        for name in names:
            if hasattr(result, name):
                return getattr(result, name)
        return None

    status = get("message", "status")
    record = {
        "robot": robot_file.name,
        "file": None if robot_file.path is None else str(robot_file.path),
        "tube_names": list(robot_file.tube_names),
        "target_mm": 1e3 * target,
        "success": bool(np.asarray(get("success"))),
        "status": status if isinstance(status, str) else _jsonable(status),
        "iterations": get("num_iterations", "num_steps"),
        "rotation_deg": np.rad2deg(np.asarray(get("rotation"))),
        "translation_mm": 1e3 * np.asarray(get("translation")),
        "tip_position_mm": 1e3 * np.asarray(get("tip_position")),
        "position_error_mm": 1e3 * np.asarray(get("position_error")),
    }
    return _jsonable(record)


def _print_ik(record: dict) -> None:
    click.echo(record["robot"] or "robot")
    target = ", ".join(f"{v:.3f}" for v in record["target_mm"])
    outcome = "reached" if record["success"] else "NOT reached"
    click.echo(f"target (mm): ({target}) {outcome}: {record['status']}")
    if record["tip_position_mm"] is not None:
        tip = ", ".join(f"{v:.3f}" for v in record["tip_position_mm"])
        click.echo(f"tip (mm): ({tip}), error {record['position_error_mm']:.4g} mm")
    click.echo(f"iterations: {record['iterations']}")
    width = max(4, *(len(n) for n in record["tube_names"]))
    click.echo(f"{'tube':<{width}}  rotation (deg)  translation (mm)")
    for name, a, b in zip(record["tube_names"], record["rotation_deg"], record["translation_mm"]):
        click.echo(f"{name:<{width}}  {a:>14.2f}  {b:>16.2f}")


@cli.command()
@_ROBOT
@click.option(
    "--tube",
    type=click.IntRange(min=1),
    default=None,
    help="Which tube to rotate, 1 = innermost (default: the outermost).",
)
@click.option("--from-deg", type=float, default=0.0, show_default=True, help="Start angle, deg.")
@click.option("--to-deg", type=float, default=360.0, show_default=True, help="End angle, deg.")
@click.option(
    "--points", type=click.IntRange(min=2), default=181, show_default=True, help="Path points."
)
@click.option("--back", is_flag=True, help="Also sweep back from --to-deg to --from-deg.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, writable=True),
    help="Save the S-curve (tip angle against base angle) to this PNG file.",
)
@_load_options
def sweep(
    robot_file,
    tube,
    from_deg,
    to_deg,
    points,
    back,
    as_json,
    plot,
    tip_force_n,
    tip_moment_nm,
    gravity,
):
    """Rotate one tube of the robot in ROBOT.toml along a path and report snaps.

    The rotated tube's angle goes from its [actuation] rotation + FROM to + TO in POINTS
    steps, the other tubes held at the file's actuation. Each point is warm-started from
    the previous one (quasi-static motion); where the followed equilibrium branch folds,
    the robot snaps to another stable equilibrium. For example:

    \b
    cannula sweep examples/paper_robot.toml --tube 2 --back --plot s_curve.png

    Exit status: 0 on success (snaps or not), 1 for an invalid file or option, 3 when some
    point of the path has no equilibrium.
    """
    from ._sweep import sweep as sweep_

    robot_file = _load(robot_file)
    robot = robot_file.robot
    n = robot.num_tubes
    tube = n if tube is None else tube
    if tube > n:
        raise click.BadParameter(f"the robot has {n} tubes; got {tube}.", param_hint="--tube")
    j = tube - 1
    reference = 0 if j != 0 else min(1, n - 1)
    rotation, translation = _actuation(robot_file, None, None)
    loads = _loads(robot_file, tip_force_n, tip_moment_nm, gravity)
    angles = np.deg2rad(np.linspace(from_deg, to_deg, points))
    path = np.repeat(rotation[None], points, axis=0)
    path[:, j] = rotation[j] + angles
    directions = [("forward", path)] + ([("back", path[::-1])] if back else [])
    results = {}
    with _user_errors("invalid sweep"), _quiet_stability_warning():
        for name, rotations in directions:
            results[name] = sweep_(robot, rotations, translation, **loads)
    record = {"robot": robot_file.name, "rotated_tube": robot_file.tube_names[j]}
    for name, result in results.items():
        deg = np.rad2deg(np.asarray(result.rotation)[:, j] - rotation[j])
        record[name] = {
            "snap_at_deg": deg[result.snap_indices].tolist(),
            "fold_after_deg": deg[result.fold_indices].tolist(),
            "all_converged": bool(np.all(np.asarray(result.converged))),
            "all_stable": bool(np.all(np.asarray(result.stable))),
            "min_stability_margin": float(np.nanmin(np.asarray(result.stability_margin))),
        }
    if as_json:
        _echo_json(record)
    else:
        click.echo(f"rotating {record['rotated_tube']} from {from_deg:g} to {to_deg:g} deg")
        for name in results:
            r = record[name]
            snaps = ", ".join(f"{a:.1f}" for a in r["snap_at_deg"]) or "none"
            click.echo(
                f"{name:>8}: snaps at (deg) {snaps}; smallest stability margin "
                f"{r['min_stability_margin']:.3g}"
            )
    if plot:
        _use_agg()
        from ._plot import plot_sweep

        ax = None
        for (name, result), colour in zip(results.items(), ("tab:blue", "tab:red")):
            ax = plot_sweep(result, ax, tube=j, relative_to=reference, label=name, colour=colour)
        ax.figure.savefig(plot, dpi=120, bbox_inches="tight")
        if not as_json:
            click.echo(f"picture saved to {plot}")
    if not all(record[name]["all_converged"] for name in results):
        click.echo("Error: no equilibrium found at some point of the path", err=True)
        click.get_current_context().exit(NOT_FOUND)


# --------------------------------------------------------------------------------------
# calibrate

#: How the CLI shows each quantity: (factor from SI, unit).
_DISPLAY = {
    "curvature": (1.0, "1/m"),
    "straight_length": (1e3, "mm"),
    "youngs_modulus": (1e-9, "GPa"),
    "shear_modulus": (1e-9, "GPa"),
    "poisson_ratio": (1.0, ""),
    "density": (1.0, "kg/m^3"),
    "rotation_offset": (180 / math.pi, "deg"),
    "translation_offset": (1e3, "mm"),
    "tip_offset": (1e3, "mm"),
    "tip_mass": (1e3, "g"),
    "registration_rotation": (180 / math.pi, "deg"),
    "registration_translation": (1e3, "mm"),
}


def _display(name: str, unit: str) -> tuple[float, str]:
    if not unit:  # a factor (shared quantity starting from different values) or custom
        return 1.0, ""
    return _DISPLAY.get(name.split(":")[0], (1.0, unit))


def _load_measurements(path):
    from ._measurements import MeasurementFileError, load_measurements

    try:
        return load_measurements(path)
    except MeasurementFileError as error:
        raise click.ClickException(str(error)) from None
    except OSError as error:
        raise click.ClickException(f"{path}: cannot read the measurements: {error}.") from None


def _calibration_record(robot_file, measurements_path, cal, test) -> dict:
    parameters = []
    for name, unit, v0, v, se, ok in zip(
        cal.names,
        cal.units,
        cal.initial_values,
        cal.values,
        cal.standard_errors,
        cal.identifiable,
    ):
        scale, shown = _display(name, unit)
        parameters.append(
            dict(
                name=name,
                unit=shown,
                initial=scale * v0,
                fitted=scale * v if ok else None,
                standard_error=scale * se if ok else None,
                identifiable=bool(ok),
            )
        )
    reg = cal.registration
    record = {
        "robot": robot_file.name,
        "file": None if robot_file.path is None else str(robot_file.path),
        "measurements": str(measurements_path),
        "parameters": parameters,
        "registration": {
            "rotation_vector_deg": np.rad2deg(np.asarray(reg.rotation_vector)),
            "rotation_matrix": np.asarray(reg.rotation),
            "translation_mm": 1e3 * np.asarray(reg.translation),
        },
        "rotation_offset_deg": np.rad2deg(np.asarray(cal.rotation_offset)),
        "translation_offset_mm": 1e3 * np.asarray(cal.translation_offset),
        "tip_offset_mm": 1e3 * np.asarray(cal.tip_offset),
        "train_points": int(np.sum(cal.used)),
        "train_rms_mm": 1e3 * cal.rms_error,
        "train_max_mm": 1e3 * cal.max_error,
        "initial_rms_mm": 1e3 * cal.initial_rms_error,
        "converged": cal.converged,
        "message": cal.message,
        "iterations": cal.num_iterations,
        "branch_updates": cal.num_branch_updates,
        "time_s": cal.time_s,
    }
    if test is not None:
        errors = np.linalg.norm(test[0] - test[1], axis=1)
        record["held_out_points"] = int(errors.size)
        record["held_out_rms_mm"] = 1e3 * float(np.sqrt(np.nanmean(errors**2)))
        record["held_out_max_mm"] = 1e3 * float(np.nanmax(errors))
    return _jsonable(record)


def _print_calibration(record: dict, notes: list[str]) -> None:
    click.echo(
        f"{record['robot'] or 'robot'}: calibrated on {record['train_points']} measurements "
        f"from {record['measurements']}"
    )
    width = max(9, *(len(p["name"]) for p in record["parameters"]))
    click.echo(
        f"{'parameter':<{width}}  {'unit':<6}  {'initial':>11}  {'fitted':>11}  "
        f"{'± std. error':>12}"
    )
    for p in record["parameters"]:
        if p["identifiable"]:
            fitted = f"{p['fitted']:>11.5g}  {p['standard_error']:>12.2g}"
        else:
            fitted = f"{'n/a':>11}  {'not identifiable':>12}"
        click.echo(f"{p['name']:<{width}}  {p['unit'] or '-':<6}  {p['initial']:>11.5g}  {fitted}")
    reg = record["registration"]
    click.echo(
        "registration (robot base -> tracker): rotation vector ("
        + ", ".join(f"{v:.4f}" for v in reg["rotation_vector_deg"])
        + ") deg, translation ("
        + ", ".join(f"{v:.3f}" for v in reg["translation_mm"])
        + ") mm"
    )
    click.echo(
        f"train RMS {record['train_rms_mm']:.4f} mm (max {record['train_max_mm']:.4f} mm; "
        f"before the fit {record['initial_rms_mm']:.4f} mm)"
    )
    if "held_out_points" in record:
        click.echo(
            f"held-out RMS {record['held_out_rms_mm']:.4f} mm (max {record['held_out_max_mm']:.4f}"
            f" mm) on {record['held_out_points']} measurements"
        )
    click.echo(f"{record['message']}: {record['iterations']} iterations, {record['time_s']:.1f} s")
    for note in notes:
        click.echo(f"warning: {note}")


def _save_calibration_picture(cal, test, title, path) -> None:
    _use_agg()
    import matplotlib.pyplot as plt

    from ._plot import plot_calibration

    fig = plt.figure(figsize=(12, 5))
    plot_calibration(cal, fig.add_subplot(1, 2, 1, projection="3d"), kind="tips", held_out=test)
    plot_calibration(cal, fig.add_subplot(1, 2, 2), kind="residuals", held_out=test)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@cli.command()
@_ROBOT
@click.argument(
    "measurements_file", metavar="MEASUREMENTS.csv", type=click.Path(exists=True, dir_okay=False)
)
@click.option(
    "--fit",
    "fit",
    required=True,
    metavar="NAMES",
    help="What to fit, comma-separated: curvature, straight_length, youngs_modulus, "
    "poisson_ratio (or shear_modulus), rotation_offset, translation_offset, tip_offset; "
    "NAME:K for tube K only (1 = innermost), NAME:shared for one value for all tubes.",
)
@click.option(
    "--registration/--no-registration",
    default=True,
    show_default=True,
    help="Fit the rigid transform from the robot's base frame to the tracker's (else the "
    "tracker measures in the robot's base frame).",
)
@click.option(
    "--holdout",
    type=click.FloatRange(min=0, max=1, max_open=True),
    default=0.0,
    show_default=True,
    help="Fraction of the measurements held out of the fit and predicted: the last rows "
    "along a path, a random choice (--seed) with --no-path.",
)
@click.option(
    "--path/--no-path",
    default=True,
    show_default=True,
    help="The rows are a path, in the order they were measured: solve them warm-started one "
    "from the next (the branch the robot followed). --no-path: each on its own.",
)
@click.option(
    "--orientation-weight",
    type=click.FloatRange(min=0, min_open=True),
    default=0.01,
    show_default=True,
    help="With quaternion columns: m of position error per rad of orientation error.",
)
@click.option(
    "--max-iterations",
    type=click.IntRange(min=1),
    default=50,
    show_default=True,
    help="Levenberg-Marquardt iterations at most.",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="For --holdout with --no-path."
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, writable=True),
    required=True,
    help="Where to write the fitted robot (TOML; the report as comments at its top).",
)
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, writable=True),
    help="Save measured against predicted tips and the residuals (PNG).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("--verbose", is_flag=True, help="Print a line per iteration.")
@_load_options
def calibrate(
    robot_file,
    measurements_file,
    fit,
    registration,
    holdout,
    path,
    orientation_weight,
    max_iterations,
    seed,
    out,
    plot,
    as_json,
    verbose,
    tip_force_n,
    tip_moment_nm,
    gravity,
):
    """Fit the robot in ROBOT.toml to tip positions measured at known actuations.

    MEASUREMENTS.csv has one row per measurement (in the order taken), columns
    rotation_deg_1.., translation_mm_1.. (optional), x_mm, y_mm, z_mm, and optionally
    qw, qx, qy, qz and weight (see the README, "Calibration"). For example:

    \b
    cannula calibrate robot.toml tips.csv --fit curvature,straight_length \\
        --holdout 0.3 --out fitted.toml --plot fit.png

    Prints each fitted value with its standard error, the train and held-out RMS, and
    writes the fitted robot. The loads the robot carried while it was measured (a tool's
    weight, a known test force) are the file's [load] or --tip-force-n, --tip-moment-nm,
    --gravity; with a known load the fit observes stiffness itself, not only its ratios.
    Exit status: 0 on success, 1 for an invalid file or option, 3 when the fit did not
    converge (the files are written all the same).
    """
    import cannula_jax as cj

    robot_file = _load(robot_file)
    data = _load_measurements(measurements_file)
    n = robot_file.robot.num_tubes
    if data.num_tubes != n:
        raise click.ClickException(
            f"{measurements_file}: {data.num_tubes} rotation columns, but the robot in "
            f"{robot_file.path} has {n} tubes."
        )
    translations = data.translations
    if translations is None:
        translations = np.broadcast_to(robot_file.translation, data.rotations.shape)
    m = len(data)
    held = int(round(holdout * m))
    if held and m - held < 2:
        raise click.BadParameter(
            f"holding out {held} of {m} measurements leaves too few to fit.", param_hint="--holdout"
        )
    if path:
        train, test = np.arange(m - held), np.arange(m - held, m)
    else:
        order = np.random.default_rng(seed).permutation(m)
        test, train = np.sort(order[:held]), np.sort(order[held:])
    names = [f for f in fit.replace(" ", "").split(",") if f]
    # The loads the robot carried while it was measured (a known tool weight, a test force).
    loads = _loads(robot_file, tip_force_n, tip_moment_nm, gravity)
    notes = []
    with warnings.catch_warnings(record=True) as caught:
        # The command prints the library's warnings itself, after its table.
        warnings.simplefilter("always")
        try:
            cal = cj.calibrate(
                robot_file.robot,
                data.rotations[train],
                translations[train],
                data.tip_positions[train],
                fit=names,
                registration=registration,
                measured_tip_rotations=None
                if data.tip_rotations is None
                else data.tip_rotations[train],
                orientation_weight=orientation_weight,
                weights=None if data.weights is None else data.weights[train],
                path=path,
                max_iterations=max_iterations,
                verbose=verbose,
                **loads,
            )
        except ValueError as error:
            raise click.ClickException(str(error)) from None
        prediction = None
        if held:
            predicted = cal.predict(data.rotations[test], translations[test])
            prediction = (data.tip_positions[test], predicted)
    for w in caught:
        if issubclass(w.category, UserWarning):
            notes.append(str(w.message))
    record = _calibration_record(robot_file, measurements_file, cal, prediction)
    if as_json:
        _echo_json(record)
    else:
        _print_calibration(record, notes)
    report = [
        f"Calibrated by `cannula calibrate` from {measurements_file} "
        f"({record['train_points']} measurements, fit: {', '.join(names)}).",
        f"train RMS {record['train_rms_mm']:.4f} mm"
        + (
            f", held-out RMS {record['held_out_rms_mm']:.4f} mm"
            if "held_out_points" in record
            else ""
        ),
    ]
    for p in record["parameters"]:
        value = (
            f"{p['fitted']:.6g} +- {p['standard_error']:.2g}"
            if p["identifiable"]
            else "not identifiable"
        )
        report.append(f"{p['name']} = {value} {p['unit']}".rstrip())
    report.append(
        "registration (robot base -> tracker): rotation "
        + json.dumps(np.round(np.asarray(cal.registration.rotation), 9).tolist())
        + ", translation_mm "
        + json.dumps(np.round(1e3 * np.asarray(cal.registration.translation), 6).tolist())
    )
    if np.any(np.asarray(cal.rotation_offset)) or np.any(np.asarray(cal.translation_offset)):
        report.append(
            "actuator offsets (added to the commands): rotation_deg "
            + json.dumps(np.round(np.rad2deg(np.asarray(cal.rotation_offset)), 6).tolist())
            + ", translation_mm "
            + json.dumps(np.round(1e3 * np.asarray(cal.translation_offset), 6).tolist())
        )
    if np.any(np.asarray(cal.tip_offset)):
        report.append(
            "tracked point in the tip frame, mm: "
            + json.dumps(np.round(1e3 * np.asarray(cal.tip_offset), 6).tolist())
        )
    from ._robot_file import save_robot

    save_robot(
        out,
        cal.robot,
        rotation=robot_file.rotation,
        translation=robot_file.translation,
        tube_names=robot_file.tube_names,
        name=(robot_file.name or pathlib.Path(robot_file.path).stem) + " (calibrated)",
        description=robot_file.description,
        comment="\n".join(report),
        **loads,
    )
    if not as_json:
        click.echo(f"fitted robot written to {out}")
    if plot:
        title = f"{robot_file.name or pathlib.Path(robot_file.path).stem}: calibration"
        _save_calibration_picture(cal, prediction, title, plot)
        if not as_json:
            click.echo(f"picture saved to {plot}")
    if not cal.converged:
        click.echo(f"Error: the fit did not converge: {cal.message}", err=True)
        click.get_current_context().exit(NOT_FOUND)


def main(argv=None):
    """Entry point of the `cannula` console script (and `python -m cannula_jax`).

    Run as the console script (`argv` None), it leaves with `os._exit` once its output is
    flushed: tearing down the interpreter with XLA's compiled programs loaded takes
    0.4-0.7 s on a 2-core machine, a sixth of a second `cannula solve`, and the command
    has nothing left to clean up (its files are closed, JAX's cache is written as it
    compiles).
    """
    if argv is not None:
        return cli.main(args=argv, prog_name="cannula")
    try:
        cli.main(prog_name="cannula")
        status = 0
    except SystemExit as leaving:
        code = leaving.code
        if code is None or isinstance(code, int):
            status = code or 0
        else:  # sys.exit("message") prints the message and exits with 1
            print(code, file=sys.stderr)
            status = 1
    _leave(status)


def _leave(status: int) -> None:
    import logging
    import os

    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    logging.shutdown()
    os._exit(status)
