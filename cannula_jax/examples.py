"""Robots from the literature, ready to solve.

- [`paper_robot`][]: the three identical quarter-circle tubes of Rucker & Webster (2009),
  Sec. IV (OD 2 mm, ID 1 mm, E = 50 GPa, nu = 0.3, 100 mm long).
- [`three_tube_test_robot`][]: the 3-tube test robot of a published C++ implementation,
  with straight transmissions and curved tips of different lengths.
"""

import numpy as np

from ._precurvature import Arc
from ._robot import Robot
from ._tube import Tube

#: Base rotations of the paper's Fig. 3, rad (tubes 1, 2, 3).
PAPER_FIG3_ROTATION = np.deg2rad([90.0, 60.0, -45.0])
#: Base rotations of the paper's Fig. 2, rad.
PAPER_FIG2_ROTATION = np.deg2rad([0.0, 120.0, -120.0])
#: Translations of the C++ test robot's reference configuration, m.
TEST_ROBOT_TRANSLATION = np.array([-0.120, -0.100, -0.080])


def paper_tube(curvature: float = np.pi / 2 / 0.1) -> Tube:
    """One tube of the paper's examples: a quarter-circle arc by default."""
    return Tube(
        outer_diameter=2e-3,
        inner_diameter=1e-3,
        youngs_modulus=50e9,
        poisson_ratio=0.3,
        length=0.1,
        precurvature=Arc(curvature=curvature),
    )


def paper_robot() -> Robot:
    """Three identical quarter-circle tubes (the paper's Figs. 2-4).

    The tubes are an idealisation (the same OD and ID cannot nest), so building this robot
    would warn; the warning is silenced here because the paper means it.
    """
    import warnings

    from ._robot import NestingWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NestingWarning)
        return Robot((paper_tube(), paper_tube(), paper_tube()))


def three_tube_test_robot() -> Robot:
    """OD/ID 0.92/0.80, 1.10/0.97, 1.40/1.20 mm; straight/curved 190/60, 120/80, 90/40 mm;
    curvatures 25, 10, 7.142857 1/m; E = 65 GPa, nu = 0.32."""
    geometry = [
        (0.92e-3, 0.80e-3, 0.190, 0.060, 25.0),
        (1.10e-3, 0.97e-3, 0.120, 0.080, 10.0),
        (1.40e-3, 1.20e-3, 0.090, 0.040, 1.0 / 0.14),
    ]
    return Robot(
        tuple(
            Tube(
                outer_diameter=od,
                inner_diameter=id_,
                youngs_modulus=65e9,
                poisson_ratio=0.32,
                length=straight + curved,
                precurvature=Arc(curvature=kappa, start=straight),
            )
            for od, id_, straight, curved, kappa in geometry
        )
    )


__all__ = [
    "PAPER_FIG2_ROTATION",
    "PAPER_FIG3_ROTATION",
    "TEST_ROBOT_TRANSLATION",
    "paper_robot",
    "paper_tube",
    "three_tube_test_robot",
]
