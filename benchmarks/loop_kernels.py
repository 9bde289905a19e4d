"""Single-solve latency by default, with `cj.enable_loop_kernels()`, and with
`cj.enable_loop_kernels(one_core=True)`, in fresh processes.

    python -m benchmarks.loop_kernels [--cases paper staggered helical] [--rounds 2]

The option is an XLA flag read once per process (and `one_core` pins the process), so each
configuration runs in processes of its own, in turn (default, kernels, one core, default,
...: a noisy machine slows all alike), each compiling the benchmark's single `solve` and tip
Jacobian of every case (robot a constant, `cj.compiler_options()`), timing each alone
(as a loop of solves sees it) and both in turn (for their ratio), timing `cj.solve` called
from Python, and timing SciPy shooting
(`baselines.shooting`) on the same configuration in the same process, for the ratio.
Reported: the median over rounds of each process's median.
"""

import argparse

import numpy as np

SCRIPT = """
import json, os, sys, time
import cannula_jax as cj
mode = sys.argv[1]
if mode == "one_core":  # one XLA host device: several on one core cost more than pinning saves
    flags = os.environ.get("XLA_FLAGS", "").split()
    keep = [f for f in flags if not f.startswith("--xla_force_host_platform_device_count")]
    os.environ["XLA_FLAGS"] = " ".join(keep)
took = cj.enable_loop_kernels(one_core=mode == "one_core") if mode != "default" else False
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", sys.argv[2] == "float64")
import numpy as np
from benchmarks import baselines, suite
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
    # Each alone (what a loop of solves sees), then in turn for their ratio.
    solve_s, _ = timed(compiled, a0, b0, repeats=repeats)
    jac_s, _ = timed(jac, a0, b0, repeats=repeats)
    pairs = timed_side_by_side([compiled, jac], a0, b0, repeats=repeats)
    (pair_solve_s, _), (pair_jac_s, _) = pairs
    direct = lambda a, b: cj.solve(robot, a, b, throw=False)
    jax.block_until_ready(direct(a0, b0))
    direct_s, _ = timed(direct, a0, b0, repeats=repeats)
    scipy = []
    for _ in range(5):
        t0 = time.perf_counter()
        baselines.shooting(robot, np.asarray(fixed), np.asarray(base))
        scipy.append(time.perf_counter() - t0)
    rows[key] = dict(compile_solve_s=compile_s, single_ms=1e3 * solve_s, jacobian_ms=1e3 * jac_s,
                     direct_ms=1e3 * direct_s, scipy_ms=1e3 * float(np.median(scipy)),
                     jacobian_ratio=pair_jac_s / pair_solve_s,
                     tip=[float(v) for v in compiled(a0, b0).tip_position])
print(json.dumps(dict(took=took, rows=rows)))
"""


def _process(mode, cases, repeats, dtype):
    from benchmarks.suite import json_from_script

    return json_from_script(SCRIPT, mode, dtype, repeats, *cases)


def run(cases=("paper", "staggered", "helical"), rounds=2, repeats=200, dtype="float64"):
    """`{mode: {case: {figure: median over rounds}}}` for mode "default", "kernels" and
    "one_core", and the largest tip difference from the default (m)."""
    runs = {"default": [], "kernels": [], "one_core": []}
    for _ in range(rounds):
        for mode in runs:
            out = _process(mode, cases, repeats, dtype)
            if mode != "default" and not out["took"]:
                raise RuntimeError("enable_loop_kernels did not take effect in a fresh process")
            runs[mode].append(out["rows"])
    result = {}
    for mode, rows in runs.items():
        result[mode] = {
            key: {
                name: float(np.median([r[key][name] for r in rows]))
                for name in (
                    "compile_solve_s",
                    "single_ms",
                    "jacobian_ms",
                    "direct_ms",
                    "scipy_ms",
                    "jacobian_ratio",
                )
            }
            for key in cases
        }
    result["max_tip_diff_m"] = max(
        float(
            np.max(np.abs(np.asarray(runs[mode][0][key]["tip"]) - runs["default"][0][key]["tip"]))
        )
        for mode in ("kernels", "one_core")
        for key in cases
    )
    result["rounds"] = rounds
    return result


def report(result, scipy_ms=None):
    """Print the table; `scipy_ms`: SciPy shooting's median per case in the main run, for a
    second ratio (each process also times SciPy on its own configuration)."""
    print("\n== single solve: default, cj.enable_loop_kernels(), and one_core=True ==")
    print("   (fresh processes, in turn; vs SciPy shooting timed in the same process)")
    for key, base in result["default"].items():
        print(f"  {key}:")
        for mode, label in (
            ("default", "default"),
            ("kernels", "kernels"),
            ("one_core", "one core"),
        ):
            row = result[mode][key]
            line = (
                f"    {label:9s} solve {row['single_ms']:.3f} ms "
                f"({base['single_ms'] / row['single_ms']:.2f}x the default), tip Jacobian "
                f"{row['jacobian_ms']:.3f} ms ({row['jacobian_ratio']:.2f}x a solve, in turn), "
                f"from Python {row['direct_ms']:.3f} ms, compile "
                f"{row['compile_solve_s']:.1f} s, SciPy shooting {row['scipy_ms']:.1f} ms: "
                f"{row['scipy_ms'] / row['single_ms']:.0f}x"
            )
            if scipy_ms and key in scipy_ms:
                line += f" ({scipy_ms[key] / row['single_ms']:.0f}x the main run's SciPy)"
            print(line)
    print(f"  largest tip difference from the default: {result['max_tip_diff_m']:.1e} m")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=["paper", "staggered", "helical"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    from benchmarks.run import one_device_per_core

    one_device_per_core()
    result = run(args.cases, args.rounds, args.repeats)
    report(result)


if __name__ == "__main__":
    main()
