r"""Measurement files: commanded actuations and tracked tip positions, as CSV.

One row per measurement, in the order they were taken (the order matters along a path:
see [`calibrate`][]'s `path`), a header row naming the columns, units in the names:

```text
rotation_deg_1,rotation_deg_2,translation_mm_1,translation_mm_2,x_mm,y_mm,z_mm
0.0,0.0,-120.0,-80.0,1.234,-55.71,103.0
```

| columns | meaning |
| --- | --- |
| `rotation_deg_1` ... `rotation_deg_n` | commanded base rotation of each tube, deg, 1 = innermost |
| `translation_mm_1` ... `translation_mm_n` | commanded translation $\beta_i \le 0$, mm (optional: the robot file's `[actuation]` when absent) |
| `x_mm`, `y_mm`, `z_mm` | the tracked point, tracker frame, mm |
| `qw`, `qx`, `qy`, `qz` | optional: the measured tip orientation, a unit quaternion (scalar first), tracker frame |
| `weight` | optional: the measurement's weight in the fit ($\ge 0$; 0 leaves it out) |

Lines starting with `#` are comments. Names are case-insensitive; columns may come in
any order; an unknown column is an error (with a suggestion), since a misspelt one would
otherwise be ignored.
"""

import csv
import dataclasses
import difflib
import math
import pathlib
import re

import numpy as np


class MeasurementFileError(ValueError):
    """A malformed measurement file; `problems` lists every problem found."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        if len(self.problems) == 1:
            text = f"{source}: {self.problems[0]}"
        else:
            lines = "\n".join(f"  - {p}" for p in self.problems[:20])
            more = f"\n  ... and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
            text = f"{source}: {len(self.problems)} problems:\n{lines}{more}"
        super().__init__(text)


@dataclasses.dataclass(frozen=True)
class Measurements:
    """Measured tips at commanded actuations, SI units (what a measurement file holds).

    **Attributes:**

    - `rotations`: `(m, n)` commanded base rotations, rad.
    - `translations`: `(m, n)` commanded translations, m, or `None` (not in the file).
    - `tip_positions`: `(m, 3)` tracked points, tracker frame, m.
    - `tip_rotations`: `(m, 3, 3)` measured tip frames (columns: body axes), or `None`.
    - `weights`: `(m,)` or `None`.
    - `path`: where it was read from, if anywhere.
    """

    rotations: np.ndarray
    translations: np.ndarray | None
    tip_positions: np.ndarray
    tip_rotations: np.ndarray | None = None
    weights: np.ndarray | None = None
    path: pathlib.Path | None = None

    @property
    def num_tubes(self) -> int:
        return self.rotations.shape[1]

    def __len__(self) -> int:
        return self.rotations.shape[0]

    def take(self, rows) -> "Measurements":
        """The measurements at `rows` (indices or a boolean mask), in that order."""
        pick = lambda x: None if x is None else x[rows]  # noqa: E731
        return Measurements(
            rotations=self.rotations[rows],
            translations=pick(self.translations),
            tip_positions=self.tip_positions[rows],
            tip_rotations=pick(self.tip_rotations),
            weights=pick(self.weights),
            path=self.path,
        )


_NUMBERED = re.compile(r"^(rotation_deg|translation_mm)_(\d+)$")
_FIXED = ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "weight")


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """`(..., 4)` unit quaternions (w, x, y, z) to `(..., 3, 3)` rotation matrices."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """`(..., 3, 3)` rotation matrices to unit quaternions (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, M in enumerate(flat):
        # Shepperd's method: divide by the largest of the four candidates.
        t = np.trace(M)
        candidates = [t, M[0, 0], M[1, 1], M[2, 2]]
        i = int(np.argmax(candidates))
        if i == 0:
            s = 2 * math.sqrt(1 + t)
            q = [s / 4, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        elif i == 1:
            s = 2 * math.sqrt(1 + M[0, 0] - M[1, 1] - M[2, 2])
            q = [(M[2, 1] - M[1, 2]) / s, s / 4, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        elif i == 2:
            s = 2 * math.sqrt(1 + M[1, 1] - M[0, 0] - M[2, 2])
            q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, s / 4, (M[1, 2] + M[2, 1]) / s]
        else:
            s = 2 * math.sqrt(1 + M[2, 2] - M[0, 0] - M[1, 1])
            q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, s / 4]
        q = np.asarray(q)
        out[k] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def _expected(n: int | None) -> str:
    tubes = "K" if n is None else f"1..{n}"
    return (
        f"rotation_deg_{tubes}, translation_mm_{tubes} (optional), x_mm, y_mm, z_mm, and "
        "optionally qw, qx, qy, qz and weight"
    )


def load_measurements(path: str | pathlib.Path) -> Measurements:
    """Read a measurement file (CSV; format in the README, "Calibration").

    **Returns:** [`Measurements`][] in SI units. **Raises:** [`MeasurementFileError`][]
    (a `ValueError`) naming the file, the line and the column; `FileNotFoundError`.
    """
    path = pathlib.Path(path)
    with path.open(newline="", encoding="utf-8-sig") as f:
        lines = [(i, line) for i, line in enumerate(f, start=1)]
    body = [(i, line) for i, line in lines if line.strip() and not line.lstrip().startswith("#")]
    source = str(path)
    if not body:
        raise MeasurementFileError(source, ["no header row and no measurements."])
    reader = csv.reader([line for _, line in body])
    rows = list(reader)
    numbers = [i for i, _ in body]
    header = [h.strip().lower() for h in rows[0]]
    problems: list[str] = []
    rotation_cols: dict[int, int] = {}
    translation_cols: dict[int, int] = {}
    fixed: dict[str, int] = {}
    known = list(_FIXED) + ["rotation_deg_1", "translation_mm_1"]
    for col, name in enumerate(header):
        match = _NUMBERED.match(name)
        if match:
            target = rotation_cols if match.group(1) == "rotation_deg" else translation_cols
            key = int(match.group(2))
        elif name in _FIXED:
            target, key = fixed, name
        else:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"; did you mean `{close[0]}`?" if close else f"; expected {_expected(None)}."
            problems.append(f"line {numbers[0]}: unknown column `{name}`{hint}")
            continue
        if key in target:
            problems.append(f"line {numbers[0]}: column `{name}` appears twice.")
            continue
        target[key] = col
    n = len(rotation_cols)
    if n == 0:
        problems.append(
            f"line {numbers[0]}: no `rotation_deg_1`... columns; expected {_expected(None)}."
        )
    if sorted(rotation_cols) != list(range(1, n + 1)):
        problems.append(
            f"line {numbers[0]}: rotation columns must be rotation_deg_1..rotation_deg_{n} "
            f"(one per tube, innermost first); got tubes {sorted(rotation_cols)}."
        )
    if translation_cols and sorted(translation_cols) != list(range(1, n + 1)):
        problems.append(
            f"line {numbers[0]}: translation columns must be translation_mm_1..translation_mm_{n}"
            f", one per rotation column; got tubes {sorted(translation_cols)}."
        )
    for name in ("x_mm", "y_mm", "z_mm"):
        if name not in fixed:
            problems.append(f"line {numbers[0]}: missing column `{name}` (tracked point, mm).")
    quaternion = [q for q in ("qw", "qx", "qy", "qz") if q in fixed]
    if quaternion and len(quaternion) != 4:
        problems.append(
            f"line {numbers[0]}: give all of qw, qx, qy, qz (a unit quaternion, scalar first) "
            f"or none; got {', '.join(quaternion)}."
        )
    if problems:
        raise MeasurementFileError(source, problems)
    if len(rows) == 1:
        raise MeasurementFileError(source, ["a header but no measurements."])

    data = np.full((len(rows) - 1, len(header)), np.nan)
    for r, (line, row) in enumerate(zip(numbers[1:], rows[1:])):
        if len(row) != len(header):
            problems.append(f"line {line}: {len(row)} values for {len(header)} columns.")
            continue
        for col, text in enumerate(row):
            try:
                value = float(text)
            except ValueError:
                problems.append(f"line {line}, column `{header[col]}`: not a number: {text!r}.")
                continue
            if not math.isfinite(value):
                problems.append(f"line {line}, column `{header[col]}`: not finite: {text!r}.")
            data[r, col] = value
    if problems:
        raise MeasurementFileError(source, problems)
    get = lambda col: data[:, col]  # noqa: E731
    rotations = np.deg2rad(np.stack([get(rotation_cols[k]) for k in range(1, n + 1)], 1))
    translations = None
    if translation_cols:
        translations = 1e-3 * np.stack([get(translation_cols[k]) for k in range(1, n + 1)], 1)
    tips = 1e-3 * np.stack([get(fixed[c]) for c in ("x_mm", "y_mm", "z_mm")], 1)
    tip_rotations = None
    if quaternion:
        q = np.stack([get(fixed[c]) for c in ("qw", "qx", "qy", "qz")], 1)
        norm = np.linalg.norm(q, axis=1)
        for r in np.flatnonzero(np.abs(norm - 1) > 1e-3):
            problems.append(
                f"line {numbers[1 + r]}: the quaternion (qw, qx, qy, qz) must have unit norm; "
                f"got {norm[r]:.6g}."
            )
        tip_rotations = quaternion_to_matrix(q)
    weights = None
    if "weight" in fixed:
        weights = get(fixed["weight"])
        for r in np.flatnonzero(weights < 0):
            problems.append(f"line {numbers[1 + r]}, column `weight`: must be >= 0.")
    if problems:
        raise MeasurementFileError(source, problems)
    return Measurements(rotations, translations, tips, tip_rotations, weights, path)


def save_measurements(
    path: str | pathlib.Path,
    rotations,
    translations,
    tip_positions,
    *,
    tip_rotations=None,
    weights=None,
    comment: str | None = None,
) -> None:
    """Write measurements (SI arrays, as [`calibrate`][] takes them) to a CSV file in the
    format [`load_measurements`][] reads (mm and degrees)."""
    rotations = np.asarray(rotations, dtype=float)
    m, n = rotations.shape
    columns = [f"rotation_deg_{k}" for k in range(1, n + 1)]
    values = [np.rad2deg(rotations)]
    if translations is not None:
        translations = np.broadcast_to(np.asarray(translations, dtype=float), (m, n))
        columns += [f"translation_mm_{k}" for k in range(1, n + 1)]
        values.append(1e3 * translations)
    columns += ["x_mm", "y_mm", "z_mm"]
    values.append(1e3 * np.asarray(tip_positions, dtype=float).reshape(m, 3))
    if tip_rotations is not None:
        columns += ["qw", "qx", "qy", "qz"]
        values.append(matrix_to_quaternion(np.asarray(tip_rotations).reshape(m, 3, 3)))
    if weights is not None:
        columns.append("weight")
        values.append(np.asarray(weights, dtype=float).reshape(m, 1))
    table = np.concatenate(values, axis=1)
    with pathlib.Path(path).open("w", newline="") as f:
        if comment:
            for line in comment.splitlines():
                f.write(f"# {line}\n")
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in table:
            writer.writerow([repr(float(v)) for v in row])
