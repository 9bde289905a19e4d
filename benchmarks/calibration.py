"""Calibration benchmark: `cj.calibrate` against SciPy `least_squares` with finite differences.

    python -m benchmarks.calibration [--points 150] [--out calibration.json]
    python -m benchmarks --calibration ...       (the same case after the solver suite)

The case: the 3-tube test robot measured at `--points` actuations along a smooth path
(rotations within +-60 deg, translations within +-15 mm of the reference, no snap), seen by
a tracker through a known rigid transform, with 0.1 mm of noise. Fitted: the three
curvatures, the three straight lengths and the rotation offsets of tubes 2 and 3 (8
parameters), plus the registration (6), starting 10-25 % off.

Measured, in one process:

- `cj.calibrate` from a cold start (every compilation included: what a user waits for the
  first time), and again with everything compiled;
- SciPy `least_squares` (trust-region reflective, `x_scale="jac"`) with 2-point finite
  differences on the *same* residual function (`_Problem.residuals`, jitted, each
  measurement warm-started from its initial equilibrium), from the same start, to the same
  tolerance; its compilation is timed apart.

Both reach the same cost (checked); the ratio of the times is the figure.
"""

import argparse
import json
import os
import time
import warnings


def case(points: int):
    import equinox as eqx
    import numpy as np

    import cannula_jax as cj

    robot = cj.examples.three_tube_test_robot()
    s = np.linspace(0.0, 1.0, points)
    rotations = np.stack(
        [np.sin(2 * np.pi * s), np.sin(4 * np.pi * s + 1.0), -np.cos(2 * np.pi * s)], 1
    ) * np.deg2rad(60)
    reference = np.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    translations = reference + 0.015 * np.stack(
        [np.sin(6 * np.pi * s), np.sin(6 * np.pi * s) * 0.5, np.sin(6 * np.pi * s) * 0.2], 1
    )
    offsets = np.array([0.0, np.deg2rad(3.0), np.deg2rad(-2.0)])
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    t = np.array([0.10, 0.20, -0.05])
    path = cj.sweep(robot, rotations + offsets, translations)
    tips = np.asarray(path.solution.tip_position)
    noise = 1e-4 * np.random.default_rng(0).standard_normal(tips.shape)
    measured = tips @ R.T + t + noise
    start = eqx.tree_at(
        lambda r: (
            [x.precurvature.curvatures for x in r.tubes] + [x.precurvature.starts for x in r.tubes]
        ),
        robot,
        [x.precurvature.curvatures * f for x, f in zip(robot.tubes, (1.2, 0.85, 1.15))]
        + [x.precurvature.starts * f for x, f in zip(robot.tubes, (1.1, 0.9, 1.05))],
    )
    fit = ["curvature", "straight_length", "rotation_offset:2", "rotation_offset:3"]
    truth = {
        f"curvature:{i + 1}": float(x.precurvature.curvature) for i, x in enumerate(robot.tubes)
    }
    truth.update(
        {f"straight_length:{i + 1}": float(x.precurvature.start) for i, x in enumerate(robot.tubes)}
    )
    truth.update({"rotation_offset:2": offsets[1], "rotation_offset:3": offsets[2]})
    return start, rotations, translations, measured, fit, truth, bool(path.snap_indices.size)


def scipy_fit(setup, tolerance):
    """SciPy least_squares + 2-point finite differences on the same residuals."""
    import equinox as eqx
    import jax
    import numpy as np
    from scipy.optimize import least_squares

    from cannula_jax import _calibrate

    problem = setup.problem
    warm = _calibrate._take(setup.held, setup.rows)
    residuals = eqx.filter_jit(lambda z: problem.residuals(z, warm)[0])
    z0 = np.asarray(setup.z0)
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(residuals(jax.numpy.asarray(z0)))
    compile_s, compile_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    count = [0]

    def fun(z):
        count[0] += 1
        return np.asarray(residuals(jax.numpy.asarray(z)))

    t0, c0 = time.perf_counter(), time.process_time()
    # diff_step 1e-6: the default (sqrt(eps) ~ 1.5e-8) is below what the residuals resolve
    # (Newton stops at 1e-10 1/m), and SciPy then stalls far from the minimum.
    out = least_squares(
        fun,
        z0,
        jac="2-point",
        method="trf",
        x_scale="jac",
        diff_step=1e-6,
        ftol=tolerance,
        xtol=tolerance,
        gtol=tolerance,
    )
    run_s, run_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    return dict(
        compile_s=compile_s,
        compile_cpu_s=compile_cpu_s,
        run_s=run_s,
        run_cpu_s=run_cpu_s,
        total_s=compile_s + run_s,
        evaluations=count[0],
        iterations=int(out.njev),
        cost_mm2=float(out.cost),
        rms_mm=float(np.sqrt(2 * out.cost / (len(out.fun) / 3))),
        z=out.x,
    )


def run(points: int = 150, tolerance: float = 1e-6) -> dict:
    import jax
    import numpy as np

    import cannula_jax as cj
    from benchmarks.run import machine
    from cannula_jax import _calibrate

    start, rotations, translations, measured, fit, truth, snaps = case(points)

    # Wall time, and the process's CPU time: on a shared machine the wall time counts the
    # other tenants too; the CPU time is what the wall time would be on a quiet one (the
    # work is essentially one thread).
    t0, c0 = time.perf_counter(), time.process_time()
    cal = cj.calibrate(start, rotations, translations, measured, fit=fit, tolerance=tolerance)
    cold_s, cold_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    again = cj.calibrate(start, rotations, translations, measured, fit=fit, tolerance=tolerance)
    warm_s, warm_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    assert np.allclose(again.values, cal.values, rtol=1e-10, equal_nan=True)

    setup = _calibrate._setup(
        start,
        rotations,
        translations,
        measured,
        fit=fit,
        registration=True,
        measured_tip_rotations=None,
        orientation_weight=0.01,
        weights=None,
        path=True,
        initial_parameters=None,
        parameter_names=None,
        tip_mass=None,
        max_iterations=50,
        tolerance=tolerance,
        say=lambda *_: None,
        started=time.perf_counter(),
        solve_options={},
    )
    scipy = scipy_fit(setup, tolerance)
    scipy_values = np.asarray(setup.pmap.values(jax.numpy.asarray(scipy.pop("z"))))
    errors = {
        name: float(
            (cal.values[cal.names.index(name)] - value) / cal.standard_errors[cal.names.index(name)]
        )
        for name, value in truth.items()
    }
    ours_cost = 0.5 * float(np.sum((cal.residuals / 1e-3) ** 2))
    return dict(
        machine=machine(),
        dtype=str(jax.numpy.result_type(float)),
        points=points,
        parameters=len(cal.names),
        snaps_along_the_path=snaps,
        ours=dict(
            cold_s=cold_s,
            cold_cpu_s=cold_cpu_s,
            warm_s=warm_s,
            warm_cpu_s=warm_cpu_s,
            iterations=cal.num_iterations,
            rms_mm=1e3 * cal.rms_error,
            cost_mm2=ours_cost,
            converged=cal.converged,
            errors_in_standard_errors=errors,
        ),
        scipy=scipy,
        scipy_max_relative_difference=float(
            np.nanmax(np.abs(scipy_values - cal.values) / np.abs(cal.standard_errors))
        ),
        ratio_cold=scipy["total_s"] / cold_s,
        ratio_warm=scipy["run_s"] / warm_s,
        ratio_cold_cpu=(scipy["compile_cpu_s"] + scipy["run_cpu_s"]) / cold_cpu_s,
        ratio_warm_cpu=scipy["run_cpu_s"] / warm_cpu_s,
    )


def report(res: dict) -> None:
    ours, scipy = res["ours"], res["scipy"]
    print(
        f"calibration: {res['points']} points, {res['parameters']} parameters "
        f"({res['dtype']}, {res['machine']['device_kind']}, load {res['machine']['load_average']})"
    )
    print(
        f"  cj.calibrate        cold {ours['cold_s']:6.1f} s (CPU {ours['cold_cpu_s']:.1f} s), "
        f"compiled {ours['warm_s']:.1f} s (CPU {ours['warm_cpu_s']:.1f} s); "
        f"{ours['iterations']} iterations, RMS {ours['rms_mm']:.4f} mm"
    )
    print(
        f"  SciPy + 2-point FD  compile {scipy['compile_s']:.1f} s "
        f"(CPU {scipy['compile_cpu_s']:.1f} s) + run {scipy['run_s']:.1f} s "
        f"(CPU {scipy['run_cpu_s']:.1f} s); "
        f"{scipy['evaluations']} evaluations, RMS {scipy['rms_mm']:.4f} mm"
    )
    print(
        f"  SciPy time / ours: {res['ratio_cold']:.2f}x cold, {res['ratio_warm']:.2f}x compiled "
        f"(CPU: {res['ratio_cold_cpu']:.2f}x, {res['ratio_warm_cpu']:.2f}x); SciPy's values within "
        f"{res['scipy_max_relative_difference']:.2g} standard errors of ours"
    )
    worst = max(abs(v) for v in ours["errors_in_standard_errors"].values())
    print(f"  recovered parameters: worst {worst:.2f} standard errors from the truth")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=150)
    parser.add_argument("--out", default="calibration_benchmark.json")
    args = parser.parse_args()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    jax.config.update("jax_enable_x64", True)
    warnings.simplefilter("ignore", DeprecationWarning)
    res = run(args.points)
    report(res)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1, default=float)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
