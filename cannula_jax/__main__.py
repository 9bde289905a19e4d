"""`python -m cannula_jax`: solve the paper's Fig. 3 case and print the result."""

import sys


def main() -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from . import examples, solve

    robot = examples.paper_robot()
    rotation = examples.PAPER_FIG3_ROTATION
    solution = solve(robot, rotation)
    print("Rucker & Webster (2009), Fig. 3: three quarter-circle tubes at 90, 60, -45 deg")
    print(f"converged: {bool(solution.converged)} in {int(solution.num_steps)} Newton steps")
    tip = np.asarray(solution.tip_position) * 1e3
    print(f"tip position (mm): x = {tip[0]:.3f}, y = {tip[1]:.3f}, z = {tip[2]:.3f}")
    print("tube  rotation (deg)  base torque (N m)")
    for i, (a, m) in enumerate(zip(np.rad2deg(rotation), np.asarray(solution.base_torque))):
        print(f"{i + 1:>4}  {a:>14.1f}  {m:>17.4f}")
    print(f"elastic energy: {float(solution.energy):.6f} J  (paper: torques -0.36, -0.16, 0.52)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
