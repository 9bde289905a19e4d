"""Time `solve` on the paper's Fig. 3 robot and the 3-tube test robot.

    python benchmarks/bench_solve.py [--batch 1000] [--float32]

Reports the compile time (`lower().compile()`), single-solve latency after compile (median and
p10 over repeated calls, blocking on the outputs), batched throughput under `vmap`, and the
fraction converged. The side-by-side SciPy baselines and the JSON report belong to the
benchmark suite that builds on this script.
"""

import argparse
import time
import warnings

import jax
import numpy as np


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--float32", action="store_true")
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", not args.float32)
    import jax.numpy as jnp

    import cannula_jax as cj

    warnings.simplefilter("ignore", cj.NestingWarning)
    cases = {
        "paper Fig. 3": (cj.examples.paper_robot(), np.zeros(3)),
        "3-tube test robot": (
            cj.examples.three_tube_test_robot(),
            cj.examples.TEST_ROBOT_TRANSLATION,
        ),
    }
    print(f"device {jax.devices()[0]}, dtype {jnp.result_type(float)}, batch {args.batch}")
    for name, (robot, translation) in cases.items():
        translation = jnp.asarray(translation)
        one = jax.jit(lambda a, b, robot=robot: cj.solve(robot, a, b, throw=False))
        a0 = jnp.asarray(cj.examples.PAPER_FIG3_ROTATION)
        t0 = time.perf_counter()
        compiled = one.lower(a0, translation).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(a0, translation))
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(a0, translation))
            times.append(time.perf_counter() - t0)
        key = jax.random.PRNGKey(0)
        rotations = jax.random.uniform(key, (args.batch, 3), minval=-np.pi, maxval=np.pi)
        translations = jnp.tile(translation, (args.batch, 1))
        batch = jax.jit(jax.vmap(lambda a, b, robot=robot: cj.solve(robot, a, b, throw=False)))
        batch = batch.lower(rotations, translations).compile()
        jax.block_until_ready(batch(rotations, translations))
        t0 = time.perf_counter()
        out = jax.block_until_ready(batch(rotations, translations))
        rate = args.batch / (time.perf_counter() - t0)
        print(
            f"{name:>18}: compile {compile_s:.1f} s, single {np.median(times) * 1e3:.2f} ms "
            f"(p10 {np.percentile(times, 10) * 1e3:.2f}), batched {rate:.0f} solves/s, "
            f"converged {float(out.converged.mean()):.3f}"
        )


if __name__ == "__main__":
    main()
