"""Deflection-based force sensing (`cj.estimate_tip_force`): accuracy and cost.

    python -m benchmarks.force_sensing [--draws 200] [--batch 256] [--out force.json]

On the 3-tube test robot at one actuation: synthetic tips from `cj.solve` under known tip
forces plus Gaussian noise (0.1 mm), estimated one by one. Reports the errors in reported
standard deviations (force components, and the Mahalanobis distance), the ratio of the
sample spread to the reported standard deviations, the compile times (separately, via
`lower().compile()`), the latency of one estimate (the public call, the whole call under
one `jit`, and a call started from the previous estimate), and the throughput of
`jax.vmap` over a batch of measurements at one actuation, and with the actuation batched
too (as for measurements along a motion: the start equilibrium is then solved per
element). Float64, the default device; outputs are blocked on.
"""

import argparse
import json
import os
import platform
import time

ROTATION = [0.4, -1.3, 2.0]
FORCES = [[0.03, -0.02, 0.01], [-0.05, 0.01, 0.0], [0.0, 0.04, -0.02], [0.01, 0.01, 0.03]]
SIGMA = 1e-4


def _timed(f, repeat=1):
    import jax

    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        out = jax.block_until_ready(f())
        times.append(time.perf_counter() - start)
    return out, times


def run(draws: int, batch: int, seed: int = 0) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import cannula_jax as cj

    robot = cj.examples.three_tube_test_robot()
    a = jnp.asarray(ROTATION)
    b = jnp.asarray(cj.examples.TEST_ROBOT_TRANSLATION)
    rng = np.random.default_rng(seed)
    report = dict(
        device=str(jax.devices()[0]),
        platform=platform.processor() or platform.machine(),
        dtype="float64",
        noise_m=SIGMA,
        load_average=os.getloadavg(),
    )

    def estimate(a, b, z):
        return cj.estimate_tip_force(robot, a, b, z, noise=SIGMA)

    truths = [
        cj.solve(robot, a, b, tip_force=jnp.asarray(f), tip_moment=jnp.zeros(3)) for f in FORCES
    ]

    # Accuracy: draws per force, one by one (the public call).
    in_sd, mahalanobis, spread, iterations = [], [], [], []
    for f, sol in zip(FORCES, truths):
        zs = np.asarray(sol.tip_position) + SIGMA * rng.standard_normal((draws, 3))
        errors, sds = [], []
        for z in zs:
            est = estimate(a, b, jnp.asarray(z))
            e = np.asarray(est.tip_force) - f
            errors.append(e)
            sds.append(np.asarray(est.standard_deviation))
            mahalanobis.append(float(np.sqrt(e @ np.linalg.solve(np.asarray(est.covariance), e))))
            iterations.append(int(est.num_iterations))
        errors, sds = np.array(errors), np.array(sds)
        in_sd.append(errors / sds)
        spread.append((np.std(errors, axis=0) / np.mean(sds, axis=0)).tolist())
    in_sd = np.concatenate(in_sd)
    report["accuracy"] = dict(
        draws_per_force=draws,
        forces_N=FORCES,
        abs_error_in_sd_median=float(np.median(np.abs(in_sd))),
        abs_error_in_sd_p99=float(np.quantile(np.abs(in_sd), 0.99)),
        abs_error_in_sd_max=float(np.max(np.abs(in_sd))),
        mahalanobis_median=float(np.median(mahalanobis)),
        mahalanobis_max=float(np.max(mahalanobis)),
        sample_sd_over_reported_sd=spread,
        iterations=np.bincount(iterations).tolist(),
    )

    # Latency of one estimate.
    z0 = jnp.asarray(truths[0].tip_position)
    _, public = _timed(lambda: estimate(a, b, z0), repeat=30)
    jitted = jax.jit(estimate)
    start = time.perf_counter()
    compiled = jitted.lower(a, b, z0).compile()
    compile_single = time.perf_counter() - start
    _, kernel = _timed(lambda: compiled(a, b, z0), repeat=30)
    # Tracking: the previous estimate as the start, a new measurement 0.1 mm away.
    previous = estimate(a, b, z0)
    z1 = z0 + SIGMA * jnp.asarray(rng.standard_normal(3))
    tracked, tracking = _timed(
        lambda: cj.estimate_tip_force(robot, a, b, z1, noise=SIGMA, initial_guess=previous),
        repeat=30,
    )
    report["single"] = dict(
        tracking_call_median_ms=1e3 * float(np.median(tracking)),
        tracking_iterations=int(tracked.num_iterations),
        public_call_median_ms=1e3 * float(np.median(public)),
        jit_compile_s=compile_single,
        jit_call_median_ms=1e3 * float(np.median(kernel)),
    )

    # Batched: one actuation, many measurements (the start equilibrium solved once), and
    # as many actuations as measurements.
    zs = jnp.asarray(np.asarray(z0) + SIGMA * rng.standard_normal((batch, 3)))
    same = jax.jit(jax.vmap(estimate, in_axes=(None, None, 0)))
    start = time.perf_counter()
    same_c = same.lower(a, b, zs).compile()
    compile_same = time.perf_counter() - start
    out, t_same = _timed(lambda: same_c(a, b, zs), repeat=3)
    # The same actuation as a batched array: the start equilibrium is then solved per
    # element, as for measurements taken along a motion, with the same truths.
    rotations = jnp.tile(a, (batch, 1))
    each = jax.jit(jax.vmap(estimate, in_axes=(0, None, 0)))
    start = time.perf_counter()
    each_c = each.lower(rotations, b, zs).compile()
    compile_each = time.perf_counter() - start
    out_each, t_each = _timed(lambda: each_c(rotations, b, zs), repeat=3)
    report["batched"] = dict(
        batch=batch,
        one_actuation=dict(
            compile_s=compile_same,
            seconds=float(np.median(t_same)),
            per_second=batch / float(np.median(t_same)),
            converged=float(np.mean(out.converged)),
        ),
        one_actuation_each=dict(
            compile_s=compile_each,
            seconds=float(np.median(t_each)),
            per_second=batch / float(np.median(t_each)),
            converged=float(np.mean(out_each.converged)),
        ),
    )
    return report


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=200)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    report = run(args.draws, args.batch)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
