"""How often the default answer from scratch is the lowest-energy stable equilibrium, and
what the policy costs.

    python -m benchmarks.branch_policy [--count 10000] [--out branch.json]

For each robot (the 3-tube test robot over its whole actuation space, and a two-tube robot
past its snapping threshold over all relative rotations), `count` uniform random actuations
are solved by `cj.solve_batch` with the default policy and compared with
`cj.equilibria_batch` (a multistart of about a hundred starts per actuation): wherever the
multistart finds a stable equilibrium, does the default return the stable one of lowest
potential energy? The same batch with `branch="nearest"` (one Newton solve from the first
start) gives the policy's cost, as a throughput ratio measured in the same process.
"""

import argparse
import json
import os
import time


def _setup():
    cores = os.cpu_count() or 1
    flag = f"--xla_force_host_platform_device_count={cores}"
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    import jax

    jax.config.update("jax_enable_x64", True)


def _robots():
    import numpy as np

    import cannula_jax as cj

    yield "test_robot", cj.examples.three_tube_test_robot(), None
    yield "paper", cj.examples.paper_robot(), np.zeros(3)

    kappa = 14.0  # two equal 100 mm arcs behind 50 mm transmissions: lambda L^2 = 2.5
    tubes = [
        cj.Tube(2e-3, 1e-3, 50e9, 0.15, cj.Arc(kappa, start=0.05), poisson_ratio=0.3),
        cj.Tube(2.4e-3, 2.05e-3, 50e9, 0.15, cj.Arc(kappa, start=0.05), poisson_ratio=0.3),
    ]
    yield "two_tube_past_threshold", cj.Robot(tubes), np.array([-0.05, -0.05])


def _timed(f):
    import jax

    start = time.perf_counter()
    out = jax.block_until_ready(f())
    return out, time.perf_counter() - start


def run(count: int, seed: int = 0, only=None) -> dict:
    import numpy as np

    import cannula_jax as cj

    report = {}
    for name, robot, fixed in _robots():
        if only and name not in only:
            continue
        if fixed is None:
            rotation, translation = cj.sample_actuations(robot, count, seed=seed, method="uniform")
        else:
            rng = np.random.default_rng(seed)
            rotation = rng.uniform(-np.pi, np.pi, (count, robot.num_tubes))
            translation = np.tile(fixed, (count, 1))
        # Compile outside the timing (one chunk size for all three calls).
        chunk = min(count, 4096)
        for branch in ("stable", "nearest"):
            cj.solve_batch(robot, rotation[:chunk], translation[:chunk], branch=branch)
        default, t_default = _timed(
            lambda: cj.solve_batch(robot, rotation, translation, chunk_size=chunk)
        )
        _, t_nearest = _timed(
            lambda: cj.solve_batch(robot, rotation, translation, chunk_size=chunk, branch="nearest")
        )
        found, t_multistart = _timed(
            lambda: cj.equilibria_batch(robot, rotation, translation, progress=True)
        )
        num_stable = np.asarray(found.num_stable)
        lowest = np.asarray(found.lowest_stable)
        has_stable = num_stable >= 1
        tips = np.asarray(found.tip_position)
        chosen = np.asarray(default.tip_position)
        best = tips[np.arange(count), np.maximum(lowest, 0)]
        distance = np.max(np.abs(chosen - best), axis=1)
        is_lowest = has_stable & (distance < 1e-7) & np.asarray(default.stable)
        potential = np.asarray(found.potential_energy)
        stable = np.asarray(found.stable)
        lowest_energy = np.where(
            has_stable, potential[np.arange(count), np.maximum(lowest, 0)], np.nan
        )
        excess = np.asarray(default.potential_energy) - lowest_energy
        misses = np.flatnonzero(has_stable & ~is_lowest)
        report[name] = dict(
            count=count,
            with_a_stable_equilibrium=int(has_stable.sum()),
            multistable=int((num_stable >= 2).sum()),
            default_is_lowest_stable=int(is_lowest.sum()),
            fraction_lowest=float(is_lowest.sum() / max(1, has_stable.sum())),
            misses=misses[:20].tolist(),
            miss_excess_energy_J=[float(excess[j]) for j in misses[:20]],
            flagged_multistable=int(np.asarray(default.multistable).sum()),
            flag_agrees=int(((num_stable >= 2) == np.asarray(default.multistable)).sum()),
            stable_found_by_multistart_not_default=int(
                (has_stable & ~np.asarray(default.stable)).sum()
            ),
            solves_per_s_default=count / t_default,
            solves_per_s_nearest=count / t_nearest,
            policy_cost=t_default / t_nearest,
            multistart_s=t_multistart,
            mean_newton_steps_default=float(np.mean(np.asarray(default.num_steps))),
            stable_of_found=int(stable.sum()),
        )
        print(name, json.dumps(report[name], indent=1))
    return report


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    parser.add_argument(
        "--robots", nargs="*", default=None, help="test_robot, paper, two_tube_past_threshold"
    )
    args = parser.parse_args(argv)
    _setup()
    report = run(args.count, args.seed, args.robots)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
