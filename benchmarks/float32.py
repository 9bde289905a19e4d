"""`solve_batch` in float32 against float64, side by side in one process.

    python -m benchmarks.float32 [--cases paper staggered helical] [--count 10000]
                                 [--rounds 3]

For each case, the same random actuations (the benchmark's seed) are solved by
`cj.solve_batch` in float64 and in float32 (`jax.enable_x64(False)` around the float32
calls: robot, actuations and the whole computation in single precision, with its default
Newton tolerance of 1e-4 1/m). Each is compiled first, then both are timed in turn, `rounds`
times (a noisy machine slows both alike); reported: the best time of each, the throughput
ratio, the fraction converged, and the float32 tips' distance from the float64 tips where
both converged (the float64 tip is within 1e-7 m of a tight adaptive reference on these
robots, so this is float32's accuracy) and whether both call the same equilibria stable.
"""

import argparse
import time


def _solver(key, count, seed, x64):
    import jax
    import numpy as np

    import cannula_jax as cj
    from benchmarks import suite

    with jax.enable_x64(x64):
        _, robot, base, spread, _ = suite.cases()[key]
        a, b = suite.actuations(robot, base, spread, count, seed)
        dtype = np.float64 if x64 else np.float32
        a, b = a.astype(dtype), b.astype(dtype)

    def solve():
        with jax.enable_x64(x64):
            return jax.block_until_ready(cj.solve_batch(robot, a, b))

    return solve


def run(cases=("paper", "staggered", "helical"), count=10_000, rounds=3, seed=0):
    """`{case: figures}`: throughput of each precision (/s), their ratio, the fractions
    converged, the float32 tips' distance from float64's (median, p99, max, m; the
    fraction over 1 um) and the fraction where both agree on stability."""
    import numpy as np

    out = {}
    for key in cases:
        solvers = {x64: _solver(key, count, seed, x64) for x64 in (True, False)}
        results = {x64: solve() for x64, solve in solvers.items()}  # compiles
        best = {True: np.inf, False: np.inf}
        for _ in range(rounds):
            for x64, solve in solvers.items():
                t0 = time.perf_counter()
                solve()
                best[x64] = min(best[x64], time.perf_counter() - t0)
        r64, r32 = results[True], results[False]
        both = np.asarray(r64.converged) & np.asarray(r32.converged)
        tips64 = np.asarray(r64.tip_position, np.float64)[both]
        tips32 = np.asarray(r32.tip_position, np.float64)[both]
        distance = np.linalg.norm(tips32 - tips64, axis=1) if both.any() else np.full(1, np.nan)
        out[key] = dict(
            count=count,
            float64_per_s=count / best[True],
            float32_per_s=count / best[False],
            speedup=best[True] / best[False],
            converged_float64=float(np.mean(np.asarray(r64.converged))),
            converged_float32=float(np.mean(np.asarray(r32.converged))),
            tip_distance_median_m=float(np.median(distance)),
            tip_distance_p99_m=float(np.percentile(distance, 99)),
            tip_distance_max_m=float(np.max(distance)),
            fraction_over_1um=float(np.mean(distance > 1e-6)),
            same_stability=float(np.mean(np.asarray(r64.stable) == np.asarray(r32.stable))),
        )
    return out


def report(result):
    print("\n== solve_batch in float32 against float64 (one process, in turn) ==")
    for key, r in result.items():
        print(
            f"  {key:10s} {r['count']} solves: float64 {r['float64_per_s']:.0f} /s, float32 "
            f"{r['float32_per_s']:.0f} /s ({r['speedup']:.2f}x); converged "
            f"{r['converged_float64']:.4f} / {r['converged_float32']:.4f}; float32 tip from "
            f"float64's: median {r['tip_distance_median_m']:.1e}, p99 "
            f"{r['tip_distance_p99_m']:.1e}, max {r['tip_distance_max_m']:.1e} m "
            f"({r['fraction_over_1um']:.4f} over 1 um); same stability {r['same_stability']:.4f}"
        )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=["paper", "staggered", "helical"])
    parser.add_argument("--count", type=int, default=10_000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    from benchmarks.run import one_device_per_core

    one_device_per_core()
    report(run(args.cases, args.count, args.rounds))


if __name__ == "__main__":
    main()
