"""End-to-end latency of the command line: `cannula solve ROBOT.toml --json`, first and
second call, in fresh processes with an empty compilation cache (what a new user waits for,
then every later call), and once with the cache turned off.

    python -m benchmarks.cli_latency [--robot examples/paper_robot.toml] [--repeats 3]
"""

import argparse
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _call(robot: pathlib.Path, env: dict, *extra: str) -> float:
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "cannula_jax", *extra, "solve", str(robot), "--json"],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    return time.perf_counter() - start


def run(robot: str | None = None, repeats: int = 3) -> dict:
    robot = pathlib.Path(robot) if robot else ROOT / "examples" / "paper_robot.toml"
    folder = tempfile.mkdtemp(prefix="cannula-cli-bench-")
    try:
        env = dict(os.environ, CANNULA_JAX_CACHE_DIR=folder)
        env.pop("XLA_FLAGS", None)  # the command sets its own
        first = _call(robot, env)
        second = sorted(_call(robot, env) for _ in range(repeats))
        uncached = _call(robot, env, "--no-cache")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    return dict(
        robot=str(robot.relative_to(ROOT)) if robot.is_relative_to(ROOT) else str(robot),
        first_s=first,
        second_s_median=second[len(second) // 2],
        second_s_min=second[0],
        no_cache_s=uncached,
        load_average=os.getloadavg(),
    )


def report(result: dict) -> None:
    print(
        f"\n== command line: cannula solve {result['robot']} --json (fresh processes) ==\n"
        f"  first call (empty cache) {result['first_s']:.1f} s; second call "
        f"{result['second_s_median']:.2f} s median (min {result['second_s_min']:.2f} s); "
        f"--no-cache {result['no_cache_s']:.1f} s; load {result['load_average'][0]:.1f}"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default=None)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    report(run(args.robot, args.repeats))


if __name__ == "__main__":
    main()
