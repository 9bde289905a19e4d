"""cannula_jax against SciPy, side by side in one process.

    python -m benchmarks [--size tiny|full] [--device cpu|gpu] [--cpu-devices N]
                         [--float32] [--out results.json] [--plot work_precision.png]
                         [--calibration]

For each case (the paper's Fig. 3 robot; the 3-tube test robot with staggered tubes and
random translations; a 4-tube robot with a helical inner tube) and random actuations from a
fixed seed, it measures: compile time (`lower().compile()`), single-solve latency (median
and p10, blocking on the outputs), batched throughput of `jax.vmap(cj.solve)` and of
`cj.solve_batch` at each batch size, tip-Jacobian time against solve time, peak memory,
tip error against a tight `cj.Adaptive` reference, fraction converged and stable, and the
SciPy shooting (solve_ivp DOP853 + root) and solve_bvp baselines of `benchmarks/baselines.py`
on the same equations, checking that they agree with us; then the command line's latency
(`benchmarks/cli_latency.py`), single solves with `cj.enable_loop_kernels()` in fresh
processes (`benchmarks/loop_kernels.py`) and, unless `--float32`, `solve_batch` in float32
against float64 with float32's accuracy (`benchmarks/float32.py`). It prints a table, writes every
figure to a JSON file and draws a work-precision plot (tip error against time per solve
for the integrator and step choices).

`--device gpu` needs nothing else: the same code runs on CUDA (JAX's `cuda` platform).
"""

import argparse
import json
import os
import platform
import resource
import sys
import time
import warnings

SIZES = {
    # cases, batch sizes, single-call repeats, SciPy configs, reference configs,
    # work-precision batch and choices
    "tiny": dict(
        cases=("paper",),
        batches=(64,),
        vmap_batch=64,
        repeats=20,
        scipy=2,
        reference=4,
        wp_batch=64,
        wp=(("Tsit5", 3), ("Tsit5", None)),
    ),
    "small": dict(
        cases=("paper", "staggered", "helical"),
        batches=(1000, 10000),
        vmap_batch=1000,
        repeats=50,
        scipy=5,
        reference=16,
        wp_batch=512,
        wp=(("Tsit5", 2), ("Tsit5", 3), ("Tsit5", 4), ("Tsit5", None), ("Bosh3", 4), ("Bosh3", 8)),
    ),
    "full": dict(
        cases=("paper", "staggered", "helical"),
        batches=(1000, 10000, 100000),
        vmap_batch=1000,
        repeats=200,
        scipy=10,
        reference=32,
        wp_batch=2048,
        wp=(
            ("Tsit5", 2),
            ("Tsit5", 3),
            ("Tsit5", 4),
            ("Tsit5", None),
            ("Tsit5", 12),
            ("Bosh3", 4),
            ("Bosh3", 8),
            ("Bosh3", 16),
            ("Dopri5", 3),
            ("Dopri5", 6),
        ),
    ),
}


def parse():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="full")
    parser.add_argument("--device", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument(
        "--cpu-devices",
        type=int,
        default=os.cpu_count() or 1,
        help="split the host CPU into N JAX devices, solve_batch runs on all of them "
        "(default: one per core)",
    )
    parser.add_argument("--float32", action="store_true")
    parser.add_argument("--out", default="benchmark_results.json")
    parser.add_argument("--plot", default="work_precision.png")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--calibration",
        action="store_true",
        help="also run the calibration case (benchmarks/calibration.py: cj.calibrate against "
        "SciPy least_squares with finite differences)",
    )
    return parser.parse_args()


def main():
    args = parse()
    # Platform choices must be made before JAX initialises its backends.
    os.environ["JAX_PLATFORMS"] = "cuda" if args.device == "gpu" else "cpu"
    if args.device == "cpu" and args.cpu_devices > 1:
        flag = f"--xla_force_host_platform_device_count={args.cpu_devices}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from benchmarks import suite

    size = SIZES[args.size]
    report = suite.run(args, size)
    from benchmarks import cli_latency

    report["cli"] = cli_latency.run(repeats=1 if args.size == "tiny" else 3)
    cli_latency.report(report["cli"])
    from benchmarks import loop_kernels

    report["loop_kernels"] = loop_kernels.run(
        size["cases"],
        rounds=1 if args.size == "tiny" else 2,
        repeats=size["repeats"] * 4,
        dtype="float32" if args.float32 else "float64",
    )
    loop_kernels.report(
        report["loop_kernels"],
        {k: c["scipy_shooting"]["median_ms"] for k, c in report["cases"].items()},
    )
    if not args.float32:
        from benchmarks import float32

        report["float32"] = float32.run(
            size["cases"], count=max(size["batches"]), rounds=1 if args.size == "tiny" else 3
        )
        float32.report(report["float32"])
    if args.calibration:
        from benchmarks import calibration

        report["calibration"] = calibration.run()
        calibration.report(report["calibration"])
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1, default=float)
    print(f"\nwrote {args.out} and {args.plot}")


def one_device_per_core():
    """As `python -m benchmarks` runs: the host CPU split into one XLA device per core, unless
    `XLA_FLAGS` already says how many (call before JAX starts)."""
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        flag = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


def machine() -> dict:
    import jax

    info = dict(
        platform=platform.platform(),
        processor=platform.processor() or platform.machine(),
        cpu_count=os.cpu_count(),
        python=sys.version.split()[0],
        devices=[str(d) for d in jax.devices()],
        device_kind=jax.devices()[0].device_kind,
        load_average=os.getloadavg(),
    )
    versions = {}
    for name in ("jax", "jaxlib", "diffrax", "optimistix", "equinox", "lineax", "numpy", "scipy"):
        try:
            versions[name] = __import__(name).__version__
        except Exception:  # noqa: BLE001 (an optional package may be missing)
            versions[name] = None
    info["versions"] = versions
    return info


def peak_rss_mb() -> float:
    # ru_maxrss is in kB on Linux (bytes on macOS).
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 if sys.platform != "darwin" else 1024**2)


def timed(f, *args, repeats=1):
    """Median and p10 wall time of `f(*args)`, blocking on its outputs."""
    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    import numpy as np

    return float(np.median(times)), float(np.percentile(times, 10))


def timed_side_by_side(functions, *args, repeats=1):
    """Median and p10 wall time of each of `functions` on `args`, called in turn (one call
    of each per round), so that a noisy machine slows them alike and their ratio holds."""
    import jax
    import numpy as np

    times = [[] for _ in functions]
    for _ in range(repeats):
        for f, row in zip(functions, times):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            row.append(time.perf_counter() - t0)
    return [(float(np.median(row)), float(np.percentile(row, 10))) for row in times]


warnings.simplefilter("ignore", DeprecationWarning)

if __name__ == "__main__":
    main()
