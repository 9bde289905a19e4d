"""The measurements of `python -m benchmarks` (see `run.py`)."""

import time
import warnings

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import cannula_jax as cj
from benchmarks import baselines
from benchmarks.run import machine, peak_rss_mb, timed, timed_side_by_side
from cannula_jax._robot import actuation_violations


def jit(fun):
    """`jax.jit` with the library's compiler options (`cj.compiler_options`), as the
    README tells a user who wraps library calls in a `jit` of their own."""
    options = cj.compiler_options() if hasattr(cj, "compiler_options") else {}
    return jax.jit(fun, compiler_options=options) if options else jax.jit(fun)


def helical_robot() -> cj.Robot:
    """4 tubes, innermost a helix: OD/ID 0.70/0.55, 0.95/0.80, 1.30/1.10, 1.70/1.45 mm."""
    spec = [
        (0.70e-3, 0.55e-3, 0.26, cj.Helix(curvature=12.0, torsion=4.0, start=0.18)),
        (0.95e-3, 0.80e-3, 0.20, cj.Arc(curvature=10.0, start=0.14)),
        (1.30e-3, 1.10e-3, 0.15, cj.Arc(curvature=6.0, start=0.11)),
        (1.70e-3, 1.45e-3, 0.10, cj.Arc(curvature=4.0, start=0.07)),
    ]
    return cj.Robot(
        [
            cj.Tube(
                outer_diameter=od,
                inner_diameter=id_,
                youngs_modulus=60e9,
                poisson_ratio=0.33,
                length=length,
                precurvature=prec,
            )
            for od, id_, length, prec in spec
        ]
    )


def cases():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cj.NestingWarning)
        return {
            "paper": (
                "paper Fig. 3 (3 tubes, overlapping)",
                cj.examples.paper_robot(),
                np.zeros(3),
                0.0,
                cj.examples.PAPER_FIG3_ROTATION,
            ),
            "staggered": (
                "3-tube test robot, staggered",
                cj.examples.three_tube_test_robot(),
                cj.examples.TEST_ROBOT_TRANSLATION,
                0.02,
                np.zeros(3),
            ),
            "helical": (
                "4 tubes, helical inner",
                helical_robot(),
                np.array([-0.10, -0.08, -0.06, -0.04]),
                0.015,
                np.zeros(4),
            ),
        }


def actuations(robot, base_translation, spread, count, seed):
    """Random rotations in [-pi, pi) and translations within `spread` of the base ones,
    redrawn until they satisfy the constraints."""
    rng = np.random.default_rng(seed)
    n = robot.num_tubes
    rotations = rng.uniform(-np.pi, np.pi, (count, n))
    translations = np.tile(base_translation, (count, 1))
    if spread:
        todo = np.arange(count)
        while todo.size:
            translations[todo] = base_translation + rng.uniform(-spread, spread, (todo.size, n))
            translations = np.minimum(translations, 0.0)
            todo = np.array(
                [k for k in todo if actuation_violations(robot, rotations[k], translations[k])],
                dtype=int,
            )
    return rotations, translations


def run(args, size):
    dtype = jnp.result_type(float)
    report = dict(
        machine=machine(),
        size=args.size,
        dtype=str(dtype),
        seed=args.seed,
        date=time.strftime("%Y-%m-%d %H:%M"),
        sizes=size,
        cases={},
    )
    print(f"cannula_jax benchmarks: {report['machine']['devices']}, {dtype}, size {args.size}")
    wp_data = {}
    for key in size["cases"]:
        title, robot, base_translation, spread, fixed_rotation = cases()[key]
        print(f"\n== {title} ==", flush=True)
        res = case(robot, base_translation, spread, fixed_rotation, size, args.seed)
        res["title"] = title
        res["fresh_process_memory"] = fresh_process_memory(key, max(size["batches"]), args.seed)
        report["cases"][key] = res
        table(res)
        if key == ("staggered" if "staggered" in size["cases"] else size["cases"][0]):
            wp_data = work_precision(robot, base_translation, spread, size, args.seed)
            report["work_precision"] = dict(case=key, points=wp_data)
    plot(wp_data, args.plot)
    report["peak_rss_mb"] = peak_rss_mb()
    return report


MEMORY_SCRIPT = """
import json, resource, sys
import jax
jax.config.update("jax_enable_x64", sys.argv[3] == "float64")
import numpy as np
import cannula_jax as cj
from benchmarks import suite
_, robot, base, spread, _ = suite.cases()[sys.argv[1]]
a, b = suite.actuations(robot, base, spread, int(sys.argv[2]), int(sys.argv[4]))
def peak_mb():
    # VmHWM belongs to this process image; ru_maxrss can carry the parent's over exec.
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
before = peak_mb()
out = jax.block_until_ready(cj.solve_batch(robot, a, b))
row = dict(
    batch=int(sys.argv[2]),
    peak_rss_mb=peak_mb(),
    rss_before_solve_mb=before,
    converged=float(np.mean(out.converged)),
)
try:
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        row["device_peak_mb"] = stats["peak_bytes_in_use"] / 2**20
except Exception:
    pass
print(json.dumps(row))
"""


def json_from_script(script: str, *args) -> dict:
    """Run `script` (Python source) with `args` in a fresh process at the repository root,
    with this process's environment, and parse the JSON its last line of output holds."""
    import json
    import os
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parent.parent
    done = subprocess.run(
        [sys.executable, "-c", script, *(str(a) for a in args)],
        cwd=root,
        env=dict(os.environ),
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def fresh_process_memory(key, count, seed):
    """Peak memory of `solve_batch` on `count` configurations in a process of its own (the
    main process's high-water mark includes every program compiled before)."""
    dtype = "float64" if jnp.result_type(float) == jnp.float64 else "float32"
    return json_from_script(MEMORY_SCRIPT, key, count, dtype, seed)


def pose_fields(sol):
    """The tip pose, the flags and the base torques of a solution: what a control loop or an
    inverse-kinematics step reads (not the backbone, not the error estimate)."""
    return (
        sol.tip_position,
        sol.tip_rotation,
        sol.converged,
        sol.stable,
        sol.stability_margin,
        sol.base_torque,
    )


def case(robot, base_translation, spread, fixed_rotation, size, seed):
    out = {}
    fixed_translation = jnp.asarray(base_translation)
    a0 = jnp.asarray(fixed_rotation)

    # --- single solve: compile and latency -------------------------------------------
    single = jit(lambda a, b: cj.solve(robot, a, b, throw=False))
    t0 = time.perf_counter()
    compiled = single.lower(a0, fixed_translation).compile()
    out["compile_solve_s"] = time.perf_counter() - t0
    jax.block_until_ready(compiled(a0, fixed_translation))
    out["single_ms"], out["single_p10_ms"] = (
        1e3 * t for t in timed(compiled, a0, fixed_translation, repeats=size["repeats"])
    )
    # `cj.solve` called from Python, the robot an argument (not a constant of the program):
    # what a script pays per call, validation and dispatch included.
    direct = lambda a, b: cj.solve(robot, a, b, throw=False)  # noqa: E731
    jax.block_until_ready(direct(a0, fixed_translation))
    out["direct_ms"], out["direct_p10_ms"] = (
        1e3 * t for t in timed(direct, a0, fixed_translation, repeats=size["repeats"])
    )
    sol = compiled(a0, fixed_translation)
    out["single_tip_mm"] = (1e3 * np.asarray(sol.tip_position)).tolist()
    # What a loop that reads only the tip pose, the flags and the base torques pays: under
    # the caller's `jit` XLA drops the work of what is not returned (here the error
    # estimate's two finer passes and the backbone). Side by side with the whole solution.
    pose = jit(lambda a, b: pose_fields(cj.solve(robot, a, b, throw=False)))
    pose_compiled = pose.lower(a0, fixed_translation).compile()
    jax.block_until_ready(pose_compiled(a0, fixed_translation))
    (pose_median, _), (whole_median, _) = timed_side_by_side(
        [pose_compiled, compiled], a0, fixed_translation, repeats=size["repeats"]
    )
    out["pose_only_ms"] = 1e3 * pose_median
    out["whole_over_pose_only"] = whole_median / pose_median
    out["pose_only_tip_diff_m"] = float(
        np.max(np.abs(np.asarray(pose_compiled(a0, fixed_translation)[0]) - sol.tip_position))
    )

    # --- tip Jacobian ------------------------------------------------------------------
    if hasattr(cj, "tip_jacobian"):
        jac = jit(lambda a, b: cj.tip_jacobian(robot, a, b))
        out["jacobian_method"] = "cj.tip_jacobian (6 x 2n, implicit, forward mode)"
    else:
        jac = jit(jax.jacfwd(lambda a, b: cj.solve(robot, a, b).tip_position, (0, 1)))
        out["jacobian_method"] = "jax.jacfwd of solve(...).tip_position"
    t0 = time.perf_counter()
    jac_compiled = jac.lower(a0, fixed_translation).compile()
    out["compile_jacobian_s"] = time.perf_counter() - t0
    jax.block_until_ready(jac_compiled(a0, fixed_translation))
    # Side by side with the solve (one call of each in turn): the ratio is the target.
    (jac_median, _), (solve_median, _) = timed_side_by_side(
        [jac_compiled, compiled], a0, fixed_translation, repeats=size["repeats"]
    )
    out["jacobian_ms"] = 1e3 * jac_median
    out["jacobian_over_solve"] = jac_median / solve_median

    # --- batched ----------------------------------------------------------------------
    biggest = max(size["batches"])
    rotations, translations = actuations(robot, base_translation, spread, biggest, seed)
    m = size["vmap_batch"]
    vm = jit(jax.vmap(lambda a, b: cj.solve(robot, a, b, throw=False)))
    t0 = time.perf_counter()
    vm_compiled = vm.lower(jnp.asarray(rotations[:m]), jnp.asarray(translations[:m])).compile()
    out["compile_vmap_s"] = time.perf_counter() - t0
    vm_sol = jax.block_until_ready(
        vm_compiled(jnp.asarray(rotations[:m]), jnp.asarray(translations[:m]))
    )
    t, _ = timed(vm_compiled, jnp.asarray(rotations[:m]), jnp.asarray(translations[:m]))
    out["vmap_solve"] = dict(
        batch=m,
        per_s=m / t,
        converged=float(np.mean(vm_sol.converged)),
        stable=float(np.mean(vm_sol.stable)),
    )

    out["solve_batch"] = []
    batch_result = None
    for count in size["batches"]:
        a, b = rotations[:count], translations[:count]
        t0 = time.perf_counter()
        result = jax.block_until_ready(cj.solve_batch(robot, a, b))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = jax.block_until_ready(cj.solve_batch(robot, a, b))
        t = time.perf_counter() - t0
        row = dict(
            batch=count,
            per_s=count / t,
            first_call_s=first,
            converged=float(np.mean(result.converged)),
            stable=float(np.mean(result.stable)),
            retried=float(np.mean(np.asarray(result.start) > 0)),
            newton_steps_median=float(np.median(result.num_steps)),
            peak_rss_mb=peak_rss_mb(),
        )
        stats = _device_memory()
        if stats is not None:
            row["device_peak_mb"] = stats
        out["solve_batch"].append(row)
        print(
            f"  solve_batch {count:>6}: {row['per_s']:9.0f} /s  (first call {first:.1f} s)",
            flush=True,
        )
        batch_result = result
    # same answers as vmap(solve) on the common prefix
    k = m if m <= biggest else biggest
    both = np.asarray(vm_sol.converged[:k]) & np.asarray(batch_result.converged[:k])
    out["solve_batch_vs_vmap_max_tip_diff_m"] = float(
        np.max(
            np.abs(
                np.asarray(vm_sol.tip_position)[:k][both]
                - np.asarray(batch_result.tip_position)[:k][both]
            ),
            initial=0.0,
        )
    )
    out["solve_batch_vs_vmap_same_converged"] = float(
        np.mean(np.asarray(vm_sol.converged[:k]) == np.asarray(batch_result.converged[:k]))
    )

    # --- accuracy against the tight reference (same branch: warm start from ours) --------
    r = size["reference"]
    tight = jit(
        lambda a, b, g: cj.solve(
            robot, a, b, initial_guess=g, throw=False, integrator=cj.Adaptive(), branch="nearest"
        )
    )
    errors = []
    for i in range(r):
        if not bool(batch_result.converged[i]):
            continue
        ref = tight(
            jnp.asarray(rotations[i]), jnp.asarray(translations[i]), batch_result.base_twist_rate[i]
        )
        if bool(ref.converged):
            errors.append(float(jnp.max(jnp.abs(ref.tip_position - batch_result.tip_position[i]))))
    out["tip_error_vs_adaptive_m"] = dict(
        max=max(errors, default=np.nan),
        median=float(np.median(errors)) if errors else np.nan,
        count=len(errors),
    )

    # --- SciPy baselines on the same configurations ----------------------------------------
    s = size["scipy"]
    for name, method in (
        ("scipy_shooting", baselines.shooting),
        ("scipy_solve_bvp", baselines.collocation),
    ):
        times, diffs, agree = [], [], 0
        for i in range(s):
            a_i = fixed_rotation if i == 0 else rotations[i]
            b_i = np.asarray(base_translation) if i == 0 else translations[i]
            t0 = time.perf_counter()
            tip, torque, ok = method(robot, a_i, b_i)
            times.append(time.perf_counter() - t0)
            ours = (
                np.asarray(sol.tip_position) if i == 0 else np.asarray(batch_result.tip_position[i])
            )
            if ok and np.all(np.isfinite(ours)):
                d = float(np.max(np.abs(tip - ours)))
                diffs.append(d)
                agree += d < 1e-6
        out[name] = dict(
            median_ms=1e3 * float(np.median(times)),
            configs=s,
            agree_within_1um=agree,
            max_tip_diff_m=max(diffs, default=np.nan),
        )
    best = max(row["per_s"] for row in out["solve_batch"])
    out["ratio_batch_vs_scipy_shooting"] = best * out["scipy_shooting"]["median_ms"] / 1e3
    out["ratio_single_vs_scipy_shooting"] = out["scipy_shooting"]["median_ms"] / out["single_ms"]
    out["loaded"] = loaded_case(
        robot, fixed_rotation, base_translation, rotations, translations, out, size, compiled
    )
    return out


def with_density(robot, density):
    """The same robot with every tube given a density (kg/m^3)."""
    return cj.Robot(
        [
            cj.Tube(
                outer_diameter=t.outer_diameter,
                inner_diameter=t.inner_diameter,
                youngs_modulus=t.youngs_modulus,
                length=t.length,
                precurvature=t.precurvature,
                shear_modulus=t.shear_modulus,
                density=density,
            )
            for t in robot.tubes
        ]
    )


def loaded_case(
    robot, fixed_rotation, base_translation, rotations, translations, unloaded, size, unloaded_solve
):
    """The same robot under a tip force, and under its own weight (nitinol, 6450 kg/m^3),
    beside the unloaded figures of `case`: single-solve latency (timed side by side with
    the unloaded solve `unloaded_solve`, one call of each in turn), `solve_batch`
    throughput, and SciPy shooting of the loaded equations (`baselines.shooting_loaded`)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cj.NestingWarning)
        heavy = with_density(robot, 6450.0)
    EI = float(jnp.sum(robot.bending_stiffness))
    reach = float(robot.tubes[0].length + base_translation[0])
    # A force that bends the tip by a few per cent of the length: F L^2 / EI ~ 0.1.
    force = jnp.array([0.0, 0.1 * EI / reach**2, 0.0])
    gravity = jnp.array([0.0, -9.81, 0.0])
    a0, b0 = jnp.asarray(fixed_rotation), jnp.asarray(base_translation)
    out = dict(tip_force_n=np.asarray(force).tolist(), gravity_m_s2=np.asarray(gravity).tolist())
    for name, kwargs, r in (
        ("tip_force", dict(tip_force=force), robot),
        ("weight", dict(gravity=gravity), heavy),
    ):
        single = jit(lambda a, b, r=r, kwargs=kwargs: cj.solve(r, a, b, throw=False, **kwargs))
        t0 = time.perf_counter()
        compiled = single.lower(a0, b0).compile()
        compile_s = time.perf_counter() - t0
        sol = jax.block_until_ready(compiled(a0, b0))
        (median, p10), (median_unloaded, _) = timed_side_by_side(
            [compiled, unloaded_solve], a0, b0, repeats=size["repeats"]
        )
        count = min(max(size["batches"]), 10_000)
        a, b = rotations[:count], translations[:count]
        jax.block_until_ready(cj.solve_batch(r, a, b, **kwargs))
        # Side by side with the unloaded batch, in turn, best of two each.
        best = {}
        for _ in range(2):
            for key, which, extra in (("loaded", r, kwargs), ("unloaded", robot, {})):
                t0 = time.perf_counter()
                result = jax.block_until_ready(cj.solve_batch(which, a, b, **extra))
                best[key] = min(best.get(key, np.inf), time.perf_counter() - t0)
                if key == "loaded":
                    batch = result
        per_s = count / best["loaded"]
        unloaded_per_s = count / best["unloaded"]
        densities = [6450.0] * robot.num_tubes if name == "weight" else None
        times, diffs = [], []
        for i in range(size["scipy"]):
            a_i = np.asarray(fixed_rotation) if i == 0 else rotations[i]
            b_i = np.asarray(base_translation) if i == 0 else translations[i]
            t0 = time.perf_counter()
            ref = baselines.shooting_loaded(
                robot,
                a_i,
                b_i,
                tip_force=np.asarray(kwargs.get("tip_force", np.zeros(3))),
                gravity=np.asarray(kwargs["gravity"]) if "gravity" in kwargs else None,
                densities=densities,
            )
            times.append(time.perf_counter() - t0)
            ours = np.asarray(sol.tip_position) if i == 0 else np.asarray(batch.tip_position[i])
            if ref["success"] and np.all(np.isfinite(ours)):
                diffs.append(float(np.max(np.abs(ref["tip_position"] - ours))))
        scipy_ms = 1e3 * float(np.median(times))
        out[name] = dict(
            compile_solve_s=compile_s,
            single_ms=1e3 * median,
            single_p10_ms=1e3 * p10,
            unloaded_single_ms=1e3 * median_unloaded,
            single_over_unloaded=median / median_unloaded,
            solve_batch=dict(batch=count, per_s=per_s, converged=float(np.mean(batch.converged))),
            unloaded_batch_per_s=unloaded_per_s,
            batch_over_unloaded=per_s / unloaded_per_s,
            scipy_shooting_ms=scipy_ms,
            scipy_max_tip_diff_m=max(diffs, default=np.nan),
            scipy_agree_within_1um=int(sum(d < 1e-6 for d in diffs)),
            ratio_single_vs_scipy_shooting=scipy_ms / (1e3 * median),
            ratio_batch_vs_scipy_shooting=per_s * scipy_ms / 1e3,
        )
        print(
            f"  loaded ({name}): single {1e3 * median:.3f} ms "
            f"({out[name]['single_over_unloaded']:.2f}x unloaded), batch {per_s:.0f} /s "
            f"({out[name]['batch_over_unloaded']:.2f}x unloaded), SciPy {scipy_ms:.1f} ms",
            flush=True,
        )
    return out


def _device_memory():
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 (CPU devices have none)
        return None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / 2**20


SOLVERS = {"Tsit5": diffrax.Tsit5(), "Bosh3": diffrax.Bosh3(), "Dopri5": diffrax.Dopri5()}


def work_precision(robot, base_translation, spread, size, seed):
    count = size["wp_batch"]
    rotations, translations = actuations(robot, base_translation, spread, count, seed + 1)
    r = min(size["reference"], count)
    tight = jit(
        lambda a, b, g: cj.solve(
            robot, a, b, initial_guess=g, throw=False, integrator=cj.Adaptive(), branch="nearest"
        )
    )
    points, reference = [], {}
    print("  work-precision:", flush=True)
    for name, steps in size["wp"]:
        integrator = cj.FixedSteps(solver=SOLVERS[name], steps=steps)
        per_section = integrator.points_per_section * int(integrator.substeps(robot))
        call = lambda: cj.solve_batch(
            robot,
            rotations,
            translations,  # noqa: E731
            integrator=integrator,
            branch="nearest",
        )
        result = jax.block_until_ready(call())
        t0 = time.perf_counter()
        result = jax.block_until_ready(call())
        t = (time.perf_counter() - t0) / count
        errors = []
        for i in range(r):
            if not bool(result.converged[i]):
                continue
            # The reference is warm-started from this result, so that it checks the same
            # equilibrium (the branch reached can differ between integrators).
            key = (i, tuple(np.round(np.asarray(result.base_twist_rate[i]), 6)))
            if key not in reference:
                ref = tight(
                    jnp.asarray(rotations[i]),
                    jnp.asarray(translations[i]),
                    result.base_twist_rate[i],
                )
                reference[key] = np.asarray(ref.tip_position) if bool(ref.converged) else None
            if reference[key] is not None:
                tip = np.asarray(result.tip_position[i])
                errors.append(float(np.max(np.abs(reference[key] - tip))))
        # The default gives each section the steps its own bending needs, up to the cap.
        varying = steps is None and integrator.per_section
        label = f"{name}, {'<= ' if varying else ''}{per_section} steps/section" + (
            " (default)" if steps is None else ""
        )
        point = dict(
            label=label,
            solver=name,
            steps=per_section,
            per_section=varying,
            us_per_solve=1e6 * t,
            max_tip_error_m=max(errors, default=np.nan),
            converged=float(np.mean(result.converged)),
        )
        points.append(point)
        print(
            f"    {label:<38} {point['us_per_solve']:8.1f} us/solve, "
            f"tip error {point['max_tip_error_m']:.2e} m",
            flush=True,
        )
    return points


def table(res):
    sb = res["solve_batch"]
    rows = [
        (
            "compile solve / jacobian / vmap(solve)",
            f"{res['compile_solve_s']:.1f} / {res['compile_jacobian_s']:.1f} / "
            f"{res['compile_vmap_s']:.1f} s",
        ),
        ("single solve, median (p10)", f"{res['single_ms']:.3f} ({res['single_p10_ms']:.3f}) ms"),
        (
            "cj.solve from Python, median (p10)",
            f"{res['direct_ms']:.3f} ({res['direct_p10_ms']:.3f}) ms",
        ),
        (
            "tip pose and flags only (solve / it)",
            f"{res['pose_only_ms']:.3f} ms ({res['whole_over_pose_only']:.2f}x), tip diff "
            f"{res['pose_only_tip_diff_m']:.1e} m",
        ),
        (
            "tip Jacobian / solve",
            f"{res['jacobian_ms']:.3f} ms = {res['jacobian_over_solve']:.2f}x",
        ),
        (
            f"vmap(solve), {res['vmap_solve']['batch']}",
            f"{res['vmap_solve']['per_s']:.0f} /s, converged {res['vmap_solve']['converged']:.3f}",
        ),
    ]
    for row in sb:
        rows.append(
            (
                f"solve_batch, {row['batch']}",
                f"{row['per_s']:.0f} /s, converged {row['converged']:.3f}, stable "
                f"{row['stable']:.3f}, retried {row['retried']:.3f}, RSS "
                f"{row['peak_rss_mb']:.0f} MB",
            )
        )
    rows += [
        (
            "solve_batch vs vmap(solve): max tip diff",
            f"{res['solve_batch_vs_vmap_max_tip_diff_m']:.1e} m",
        ),
        (
            "tip error vs Adaptive (max, median)",
            f"{res['tip_error_vs_adaptive_m']['max']:.1e}, "
            f"{res['tip_error_vs_adaptive_m']['median']:.1e} m",
        ),
    ]
    for name in ("scipy_shooting", "scipy_solve_bvp"):
        b = res[name]
        rows.append(
            (
                name.replace("_", " "),
                f"{b['median_ms']:.1f} ms/solve, agree {b['agree_within_1um']}/{b['configs']}"
                f" (max diff {b['max_tip_diff_m']:.1e} m)",
            )
        )
    if "fresh_process_memory" in res:
        m = res["fresh_process_memory"]
        device = f", device peak {m['device_peak_mb']:.0f} MB" if "device_peak_mb" in m else ""
        rows.append(
            (
                f"peak RSS, solve_batch {m['batch']} alone",
                f"{m['peak_rss_mb']:.0f} MB (before the solve {m['rss_before_solve_mb']:.0f} MB)"
                + device,
            )
        )
    rows += [
        ("single vs SciPy shooting", f"{res['ratio_single_vs_scipy_shooting']:.1f}x faster"),
        ("solve_batch vs SciPy shooting", f"{res['ratio_batch_vs_scipy_shooting']:.0f}x faster"),
    ]
    for name in ("tip_force", "weight"):
        row = res.get("loaded", {}).get(name)
        if row is None:
            continue
        rows += [
            (
                f"loaded ({name}): single, compile",
                f"{row['single_ms']:.3f} ms = {row['single_over_unloaded']:.2f}x unloaded "
                f"({row['unloaded_single_ms']:.3f} ms side by side), compile "
                f"{row['compile_solve_s']:.1f} s",
            ),
            (
                f"loaded ({name}): solve_batch {row['solve_batch']['batch']}",
                f"{row['solve_batch']['per_s']:.0f} /s = {row['batch_over_unloaded']:.2f}x "
                f"unloaded ({row['unloaded_batch_per_s']:.0f} /s side by side), converged "
                f"{row['solve_batch']['converged']:.3f}",
            ),
            (
                f"loaded ({name}): SciPy shooting",
                f"{row['scipy_shooting_ms']:.1f} ms; single "
                f"{row['ratio_single_vs_scipy_shooting']:.1f}x, batch "
                f"{row['ratio_batch_vs_scipy_shooting']:.0f}x faster; max diff "
                f"{row['scipy_max_tip_diff_m']:.1e} m",
            ),
        ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")


def plot(points, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name in SOLVERS:
        pts = [p for p in points if p["solver"] == name]
        if pts:
            ax.loglog(
                [p["us_per_solve"] for p in pts],
                [max(p["max_tip_error_m"], 1e-16) for p in pts],
                "o-",
                label=name,
            )
            for p in pts:
                ax.annotate(
                    ("<=" if p.get("per_section") else "") + str(p["steps"]),
                    (p["us_per_solve"], max(p["max_tip_error_m"], 1e-16)),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=8,
                )
    ax.axhline(1e-6, color="grey", lw=0.8, ls="--", label="1 µm target")
    ax.set_xlabel("time per solve in solve_batch (µs)")
    ax.set_ylabel("max tip error vs Adaptive reference (m)")
    ax.set_title("work-precision (labels: steps per section)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
