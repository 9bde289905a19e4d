"""Single-solve latency with and without `cj.enable_loop_kernels()`, in fresh processes.

    python -m benchmarks.loop_kernels [--cases paper staggered helical] [--rounds 2]

The option is an XLA flag read once per process, so each configuration runs in processes
of its own, in turn (default, kernels, default, kernels, ...: a noisy machine slows both
alike), each compiling the benchmark's single `solve` and tip Jacobian of every case (robot a
constant, `cj.compiler_options()`), timing them side by side, and timing `cj.solve` called
from Python. Reported: the median over rounds of each process's median.
"""

import argparse
import os

import numpy as np

SCRIPT = """
import json, sys, time
import cannula_jax as cj
took = cj.enable_loop_kernels() if sys.argv[1] == "kernels" else False
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", sys.argv[2] == "float64")
from benchmarks import suite
from benchmarks.run import timed, timed_side_by_side
repeats = int(sys.argv[3])
rows = {}
for key in sys.argv[4:]:
    _, robot, base, _, fixed = suite.cases()[key]
    a0, b0 = jnp.asarray(fixed), jnp.asarray(base)
    single = suite.jit(lambda a, b: cj.solve(robot, a, b, throw=False))
    t0 = time.perf_counter()
    compiled = single.lower(a0, b0).compile()
    compile_s = time.perf_counter() - t0
    jac = suite.jit(lambda a, b: cj.tip_jacobian(robot, a, b)).lower(a0, b0).compile()
    jax.block_until_ready((compiled(a0, b0), jac(a0, b0)))
    (solve_s, _), (jac_s, _) = timed_side_by_side([compiled, jac], a0, b0, repeats=repeats)
    direct = lambda a, b: cj.solve(robot, a, b, throw=False)
    jax.block_until_ready(direct(a0, b0))
    direct_s, _ = timed(direct, a0, b0, repeats=repeats)
    rows[key] = dict(compile_solve_s=compile_s, single_ms=1e3 * solve_s, jacobian_ms=1e3 * jac_s,
                     direct_ms=1e3 * direct_s,
                     tip=[float(v) for v in compiled(a0, b0).tip_position])
print(json.dumps(dict(took=took, rows=rows)))
"""


def _process(mode, cases, repeats, dtype):
    from benchmarks.suite import json_from_script

    return json_from_script(SCRIPT, mode, dtype, repeats, *cases)


def run(cases=("paper", "staggered", "helical"), rounds=2, repeats=200, dtype="float64"):
    """`{mode: {case: {figure: median over rounds}}}` for mode "default" and "kernels", and
    the largest tip difference between the two (m)."""
    runs = {"default": [], "kernels": []}
    for _ in range(rounds):
        for mode in runs:
            out = _process(mode, cases, repeats, dtype)
            if mode == "kernels" and not out["took"]:
                raise RuntimeError("enable_loop_kernels did not take effect in a fresh process")
            runs[mode].append(out["rows"])
    result = {}
    for mode, rows in runs.items():
        result[mode] = {
            key: {
                name: float(np.median([r[key][name] for r in rows]))
                for name in ("compile_solve_s", "single_ms", "jacobian_ms", "direct_ms")
            }
            for key in cases
        }
    result["max_tip_diff_m"] = max(
        float(
            np.max(
                np.abs(
                    np.asarray(runs["kernels"][0][key]["tip"])
                    - np.asarray(runs["default"][0][key]["tip"])
                )
            )
        )
        for key in cases
    )
    result["rounds"] = rounds
    return result


def report(result, scipy_ms=None):
    """Print the table; `scipy_ms`: SciPy shooting's median per case, for the ratio."""
    print("\n== single solve with cj.enable_loop_kernels() (fresh processes, in turn) ==")
    for key, base in result["default"].items():
        fast = result["kernels"][key]
        line = (
            f"  {key:10s} solve {base['single_ms']:.3f} -> {fast['single_ms']:.3f} ms "
            f"({base['single_ms'] / fast['single_ms']:.2f}x), tip Jacobian "
            f"{base['jacobian_ms']:.3f} -> {fast['jacobian_ms']:.3f} ms "
            f"({fast['jacobian_ms'] / fast['single_ms']:.2f}x a solve), from Python "
            f"{base['direct_ms']:.3f} -> {fast['direct_ms']:.3f} ms, compile "
            f"{base['compile_solve_s']:.1f} -> {fast['compile_solve_s']:.1f} s"
        )
        if scipy_ms and key in scipy_ms:
            line += f", vs SciPy shooting {scipy_ms[key] / fast['single_ms']:.0f}x"
        print(line)
    print(f"  largest tip difference between the two: {result['max_tip_diff_m']:.1e} m")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=["paper", "staggered", "helical"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    # As `python -m benchmarks` runs them: one XLA host device per core.
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        flag = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    result = run(args.cases, args.rounds, args.repeats)
    report(result)


if __name__ == "__main__":
    main()
