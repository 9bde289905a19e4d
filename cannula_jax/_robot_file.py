r"""Robot files: a concentric-tube robot described in TOML, with units in the field names.

A file lists the tubes innermost first, one `[[tube]]` table each, and optionally a default
actuation:

```toml
name = "3-tube test robot"

[[tube]]
name = "inner"
outer_diameter_mm = 0.92
inner_diameter_mm = 0.80
youngs_modulus_gpa = 65
poisson_ratio = 0.32          # or shear_modulus_gpa
length_mm = 250               # base to tip
density_kg_m3 = 6450          # optional; needed for gravity
precurvature = { kind = "arc", start_mm = 190, curvature_per_m = 25 }

[actuation]
rotation_deg = [0, 0, 0]      # alpha_i, one per tube, innermost first
translation_mm = [-120, -100, -80]   # beta_i <= 0

[load]                        # optional, world frame
tip_force_n = [0, 0.05, 0]    # on the innermost tube's tip
tip_moment_nm = [0, 0, 0]
gravity_m_s2 = [0, -9.81, 0]  # needs `density_kg_m3` in every tube
```

The precurvature kinds mirror the Python classes: `"straight"` ([`Straight`][]), `"arc"`
([`Arc`][]: `curvature_per_m` or `radius_mm`, `start_mm`), `"helix"` ([`Helix`][]:
`curvature_per_m`, `torsion_per_m`, `start_mm`) and `"piecewise"` ([`Piecewise`][]:
`starts_mm`, `curvatures_per_m`, `torsions_per_m`). `start_mm` is the arc length from the
tube's base at which the curved part begins (default 0).

Everything is checked before a single array is built, and every problem is reported at once,
each naming the file, the tube and the field, and saying what is expected. Unknown keys are
errors (with a "did you mean" hint), because a misspelt optional key would otherwise be
silently ignored and the robot quietly wrong.
"""

import dataclasses
import difflib
import math
import pathlib
import tomllib
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from ._precurvature import AbstractPrecurvature, Arc, Helix, Piecewise, Straight
from ._robot import NestingWarning, Robot, actuation_violations
from ._tube import Tube

_TOP_KEYS = ("name", "description", "idealised_nesting", "tube", "actuation", "load")
_TUBE_KEYS = (
    "name",
    "outer_diameter_mm",
    "inner_diameter_mm",
    "youngs_modulus_gpa",
    "poisson_ratio",
    "shear_modulus_gpa",
    "length_mm",
    "precurvature",
    "density_kg_m3",
)
_ACTUATION_KEYS = ("rotation_deg", "translation_mm")
_LOAD_KEYS = ("tip_force_n", "tip_moment_nm", "gravity_m_s2")
_PRECURVATURE_KEYS = {
    "straight": ("kind",),
    "arc": ("kind", "curvature_per_m", "radius_mm", "start_mm"),
    "helix": ("kind", "curvature_per_m", "torsion_per_m", "start_mm"),
    "piecewise": ("kind", "starts_mm", "curvatures_per_m", "torsions_per_m"),
}


class RobotFileError(ValueError):
    """A robot file (or dict) that is malformed or describes an impossible robot.

    `problems` lists every problem found, each naming the tube and the field; `str(error)`
    starts with the file's name.
    """

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = list(problems)
        if len(self.problems) == 1:
            text = f"{source}: {self.problems[0]}"
        else:
            lines = "\n".join(f"  - {p}" for p in self.problems)
            text = f"{source}: {len(self.problems)} problems:\n{lines}"
        super().__init__(text)


@dataclasses.dataclass(frozen=True)
class RobotFile:
    """What a robot file describes: the robot and its default actuation, in SI units.

    **Attributes:**

    - `robot`: the [`Robot`][], tubes innermost first.
    - `rotation`: `(n,)` default base rotations $\\alpha_i$, rad (the file's
      `[actuation] rotation_deg`; zeros if absent).
    - `translation`: `(n,)` default translations $\\beta_i \\le 0$, m (the file's
      `translation_mm`; zeros if absent).
    - `tube_names`: one name per tube (`"tube 1"`, ... where the file gives none).
    - `name`, `description`: the file's own, or `None`.
    - `path`: where it was read from (`None` for [`robot_from_dict`][]).
    - `tip_force`, `tip_moment`, `gravity`: the file's `[load]` (world frame, N, N m,
      m/s^2), each `None` if not given; `loads` is them as keywords for [`solve`][].

    So `cj.solve(f.robot, f.rotation, f.translation, **f.loads)` solves the file's
    default actuation under its load.
    """

    robot: Robot
    rotation: np.ndarray
    translation: np.ndarray
    tube_names: tuple[str, ...]
    name: str | None = None
    description: str | None = None
    path: pathlib.Path | None = None
    tip_force: np.ndarray | None = None
    tip_moment: np.ndarray | None = None
    gravity: np.ndarray | None = None

    @property
    def loads(self) -> dict:
        """The file's loads as keyword arguments of [`solve`][] (only those given)."""
        given = dict(tip_force=self.tip_force, tip_moment=self.tip_moment, gravity=self.gravity)
        return {k: v for k, v in given.items() if v is not None}


def load_robot(path: str | pathlib.Path) -> RobotFile:
    """Read a robot file (TOML; format in the README, "Robot files").

    **Arguments:**

    - `path`: the `.toml` file.

    **Returns:** a [`RobotFile`][].

    **Raises:** [`RobotFileError`][] (a `ValueError`) naming the file, the tube and the field
    for a malformed or physically invalid file; `FileNotFoundError` if there is no such file.
    """
    path = pathlib.Path(path)
    with path.open("rb") as f:
        try:
            data = tomllib.load(f)
        except tomllib.TOMLDecodeError as error:
            raise RobotFileError(str(path), [f"not valid TOML: {error}."]) from None
        except UnicodeDecodeError as error:
            raise RobotFileError(str(path), [f"not valid UTF-8 text: {error}."]) from None
    return _build(data, str(path), path)


def robot_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> RobotFile:
    """Build a [`RobotFile`][] from the dict a robot file parses to (same keys and units).

    **Arguments:**

    - `data`: e.g. `{"tube": [{"outer_diameter_mm": 0.92, ...}], "actuation": {...}}`.
    - `source`: how error messages name the input.
    """
    if not isinstance(data, Mapping):
        raise RobotFileError(source, [f"expected a table (dict); got {type(data).__name__}."])
    return _build(data, source, None)


# --------------------------------------------------------------------------------------
# Validation. Each helper appends to `problems` and returns None for a bad value, so that
# one pass reports everything wrong with a file.


def _unknown_keys(table: Mapping, allowed, where: str, problems: list[str], hint=None) -> set:
    """Report keys not in `allowed`; return the allowed keys suggested as corrections."""
    suggested = set()
    for key in table:
        if key in allowed:
            continue
        message = f"{where}unknown key `{key}`"
        extra = hint(key) if hint is not None else None
        close = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.6)
        if extra:
            message += f" ({extra})."
        elif close:
            message += f"; did you mean `{close[0]}`?"
            suggested.add(close[0])
        else:
            message += f"; expected one of {', '.join(f'`{k}`' for k in allowed)}."
        problems.append(message)
    return suggested


def _is_number(value) -> bool:
    # bool is an int in Python, but `length_mm = true` is certainly a mistake.
    return isinstance(value, int | float) and not isinstance(value, bool)


def _number(table, key, where, problems, expected, check=None) -> float | None:
    """The number `table[key]`; `check(x)` returns an error text or None."""
    value = table[key]
    if not _is_number(value) or not math.isfinite(value):
        problems.append(f"{where}`{key}`: expected {expected}; got {value!r}.")
        return None
    value = float(value)
    error = check(value) if check is not None else None
    if error:
        problems.append(f"{where}`{key}`: expected {expected}; got {value:g} ({error}).")
        return None
    return value


def _numbers(table, key, where, problems, expected, length=None) -> list[float] | None:
    value = table[key]
    count = f"{length} numbers" if length is not None else "a non-empty list of numbers"
    if (
        not isinstance(value, list)
        or len(value) == 0
        or not all(_is_number(v) and math.isfinite(v) for v in value)
    ):
        problems.append(f"{where}`{key}`: expected {count} ({expected}); got {value!r}.")
        return None
    if length is not None and len(value) != length:
        problems.append(
            f"{where}`{key}`: expected {count} ({expected}); got {len(value)}: {value!r}."
        )
        return None
    return [float(v) for v in value]


def _positive(x):
    return None if x > 0 else "must be > 0"


def _tube_label(index: int, table: Mapping) -> str:
    name = table.get("name") if isinstance(table, Mapping) else None
    return f'tube {index} ("{name}")' if isinstance(name, str) else f"tube {index}"


def _precurvature(
    table, length_mm, where, problems
) -> tuple[AbstractPrecurvature | None, list[float]]:
    """The precurvature and its section starts in mm (for the range check)."""
    if not isinstance(table, Mapping):
        problems.append(
            f"{where}`precurvature`: expected a table such as "
            f'{{ kind = "arc", curvature_per_m = 10, start_mm = 50 }}; got {table!r}.'
        )
        return None, []
    kinds = ", ".join(f'"{k}"' for k in _PRECURVATURE_KEYS)
    kind = table.get("kind")
    if kind not in _PRECURVATURE_KEYS:
        close = difflib.get_close_matches(str(kind), list(_PRECURVATURE_KEYS), n=1)
        hint = f'; did you mean "{close[0]}"?' if close else "."
        got = "nothing" if kind is None else repr(kind)
        problems.append(f"{where}precurvature `kind`: expected one of {kinds}; got {got}{hint}")
        return None, []
    allowed = _PRECURVATURE_KEYS[kind]
    where = f'{where}precurvature (kind "{kind}"): '

    def belongs_elsewhere(key):
        users = [k for k, keys in _PRECURVATURE_KEYS.items() if key in keys and k != kind]
        if users:
            return f'not used by kind "{kind}"; it belongs to kind "{users[0]}"'
        return None

    before = len(problems)
    _unknown_keys(table, allowed, where, problems, hint=belongs_elsewhere)
    curvature_text = "a curvature in 1/m (positive bends towards the tube's -y)"

    def start_check(x):
        if x < 0:
            return "arc length from the tube's base must be >= 0"
        if length_mm is not None and x > length_mm:
            return f"beyond the tube's end, `length_mm` = {length_mm:g}"
        return None

    start_text = "the arc length from the tube's base where the curved part begins, mm"
    start = 0.0
    if "start_mm" in table:
        start = _number(table, "start_mm", where, problems, start_text, start_check)
    if kind == "straight":
        return Straight(), []
    if kind == "arc":
        if ("curvature_per_m" in table) == ("radius_mm" in table):
            problems.append(
                f"{where}give exactly one of `curvature_per_m` (1/m) and `radius_mm` "
                "(the arc's radius, mm; curvature = 1000 / radius_mm)."
            )
            return None, []
        if "radius_mm" in table:
            radius = _number(table, "radius_mm", where, problems, "a radius in mm", _positive)
            curvature = None if radius is None else 1e3 / radius
        else:
            curvature = _number(table, "curvature_per_m", where, problems, curvature_text)
        if len(problems) > before:
            return None, []
        return Arc(curvature=curvature, start=start * 1e-3), [start]
    if kind == "helix":
        for key in ("curvature_per_m", "torsion_per_m"):
            if key not in table:
                problems.append(f"{where}missing `{key}` (1/m).")
        if len(problems) > before:
            return None, []
        curvature = _number(table, "curvature_per_m", where, problems, curvature_text)
        torsion_text = "a torsion in 1/m (positive: a right-handed helix)"
        torsion = _number(table, "torsion_per_m", where, problems, torsion_text)
        if len(problems) > before:
            return None, []
        return Helix(curvature=curvature, torsion=torsion, start=start * 1e-3), [start]
    # piecewise
    for key in ("starts_mm", "curvatures_per_m"):
        if key not in table:
            problems.append(f"{where}missing `{key}` (a list, one entry per section).")
    if len(problems) > before:
        return None, []
    starts = _numbers(table, "starts_mm", where, problems, "section starts from the base, mm")
    count = None if starts is None else len(starts)
    curvatures = _numbers(table, "curvatures_per_m", where, problems, "1/m, one per section", count)
    torsions = None
    if "torsions_per_m" in table:
        torsions = _numbers(table, "torsions_per_m", where, problems, "1/m, one per section", count)
    if starts is not None:
        if any(b < a for a, b in zip(starts, starts[1:])):
            problems.append(f"{where}`starts_mm`: expected increasing values; got {starts}.")
        for x in starts:
            error = start_check(x)
            if error:
                problems.append(f"{where}`starts_mm`: {x:g} mm is {error}.")
                break
    if len(problems) > before:
        return None, []
    precurvature = Piecewise(
        starts=[x * 1e-3 for x in starts], curvatures=curvatures, torsions=torsions
    )
    return precurvature, starts


def _tube(index, table, problems) -> tuple[Tube | None, str, dict]:
    label = _tube_label(index, table)
    where = f"{label}: "
    if not isinstance(table, Mapping):
        problems.append(f"{label}: expected a table of fields; got {table!r}.")
        return None, label, {}
    before = len(problems)

    def hint(key):
        if key in ("kind", "curvature_per_m", "radius_mm", "torsion_per_m", "start_mm"):
            return (
                "precurvature fields go in the tube's `precurvature` table, e.g. "
                f'precurvature = {{ kind = "arc", {key} = ... }}'
            )
        return None

    suggested = _unknown_keys(table, _TUBE_KEYS, where, problems, hint=hint)
    if "name" in table and not isinstance(table["name"], str):
        problems.append(f"{where}`name`: expected a string; got {table['name']!r}.")
    for key in ("outer_diameter_mm", "inner_diameter_mm", "youngs_modulus_gpa", "length_mm"):
        if key not in table and key not in suggested:  # a misspelling was reported above
            problems.append(f"{where}missing `{key}`.")
    material = {"poisson_ratio", "shear_modulus_gpa"}
    if ("poisson_ratio" in table) == ("shear_modulus_gpa" in table) and not (material & suggested):
        problems.append(
            f"{where}give exactly one of `poisson_ratio` and `shear_modulus_gpa` "
            "(G = E / (2 (1 + nu)))."
        )
    values = {}
    specs = {
        "outer_diameter_mm": ("a positive outer diameter in mm", _positive),
        "inner_diameter_mm": (
            "an inner diameter in mm, >= 0 (0 for a solid wire)",
            lambda x: None if x >= 0 else "must be >= 0",
        ),
        "youngs_modulus_gpa": ("a positive Young's modulus in GPa (nitinol: 50-80)", _positive),
        "shear_modulus_gpa": ("a positive shear modulus in GPa", _positive),
        "poisson_ratio": (
            "a Poisson ratio in (-1, 0.5] (nitinol: about 0.3)",
            lambda x: None if -1.0 < x <= 0.5 else "outside (-1, 0.5]",
        ),
        "length_mm": ("a positive length in mm, base to tip", _positive),
        # Optional: only gravity needs it (`solve(..., gravity=...)` names the tubes without).
        "density_kg_m3": ("a positive density in kg/m^3 (nitinol: about 6450)", _positive),
    }
    for key, (expected, check) in specs.items():
        if key in table:
            values[key] = _number(table, key, where, problems, expected, check)
    od, id_ = values.get("outer_diameter_mm"), values.get("inner_diameter_mm")
    if od is not None and id_ is not None and id_ >= od:
        problems.append(
            f"{where}`inner_diameter_mm`: expected less than `outer_diameter_mm` = {od:g}; "
            f"got {id_:g}."
        )
    precurvature = Straight()
    if "precurvature" in table:
        precurvature, _ = _precurvature(
            table["precurvature"], values.get("length_mm"), where, problems
        )
    if len(problems) > before:
        return None, label, values
    material = (
        dict(poisson_ratio=values["poisson_ratio"])
        if "poisson_ratio" in values
        else dict(shear_modulus=values["shear_modulus_gpa"] * 1e9)
    )
    try:
        tube = Tube(
            outer_diameter=od * 1e-3,
            inner_diameter=id_ * 1e-3,
            youngs_modulus=values["youngs_modulus_gpa"] * 1e9,
            length=values["length_mm"] * 1e-3,
            precurvature=precurvature,
            density=values.get("density_kg_m3"),
            **material,
        )
    except ValueError as error:  # a check of Tube's own that the file checks missed
        problems.append(f"{where}{error}")
        return None, label, values
    return tube, label, values


def _build(data: Mapping, source: str, path: pathlib.Path | None) -> RobotFile:
    problems: list[str] = []
    _unknown_keys(data, _TOP_KEYS, "", problems)
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            problems.append(f"`{key}`: expected a string; got {data[key]!r}.")
    idealised = data.get("idealised_nesting", False)
    if not isinstance(idealised, bool):
        problems.append(f"`idealised_nesting`: expected true or false; got {idealised!r}.")
        idealised = False
    tables = data.get("tube")
    if tables is None or not isinstance(tables, list) or len(tables) == 0:
        problems.append(
            "expected at least one `[[tube]]` table (one per tube, innermost first); "
            + ("found none." if tables is None else f"got `tube = {tables!r}`.")
        )
        raise RobotFileError(source, problems)

    tubes, labels, values = [], [], []
    for index, table in enumerate(tables, start=1):
        tube, label, value = _tube(index, table, problems)
        tubes.append(tube)
        labels.append(label)
        values.append(value)
    n = len(tubes)

    if not idealised:
        for k in range(n - 1):
            od = values[k].get("outer_diameter_mm")
            id_next = values[k + 1].get("inner_diameter_mm")
            if od is not None and id_next is not None and od > id_next:
                problems.append(
                    f"{labels[k]}: `outer_diameter_mm` = {od:g} does not fit inside "
                    f"{labels[k + 1]} (`inner_diameter_mm` = {id_next:g}): expected an "
                    "outer diameter <= the next tube's inner diameter (tubes are listed "
                    "innermost first). To solve such tubes as if they were concentric, as "
                    "the paper's examples do, set `idealised_nesting = true` at the top of "
                    "the file."
                )

    actuation = data.get("actuation", {})
    rotation = translation = None
    where = "[actuation] "
    if not isinstance(actuation, Mapping):
        problems.append(f"`actuation`: expected a table; got {actuation!r}.")
        actuation = {}
    _unknown_keys(actuation, _ACTUATION_KEYS, where, problems)
    if "rotation_deg" in actuation:
        rotation = _numbers(
            actuation, "rotation_deg", where, problems, "base rotations, one per tube", n
        )
    if "translation_mm" in actuation:
        translation = _numbers(
            actuation,
            "translation_mm",
            where,
            problems,
            "translations beta_i <= 0, one per tube, innermost first",
            n,
        )
    load = data.get("load", {})
    where = "[load] "
    if not isinstance(load, Mapping):
        problems.append(f"`load`: expected a table; got {load!r}.")
        load = {}
    _unknown_keys(load, _LOAD_KEYS, where, problems)
    loads = {}
    for key, name, expected in (
        ("tip_force_n", "tip_force", "a world-frame tip force [fx, fy, fz] in N"),
        ("tip_moment_nm", "tip_moment", "a world-frame tip moment [mx, my, mz] in N m"),
        ("gravity_m_s2", "gravity", "a world-frame gravity [gx, gy, gz] in m/s^2"),
    ):
        if key in load:
            value = _numbers(load, key, where, problems, expected, 3)
            loads[name] = None if value is None else np.asarray(value, dtype=float)
    if "gravity_m_s2" in load:
        for k, table in enumerate(tables):
            if isinstance(table, Mapping) and "density_kg_m3" not in table:
                problems.append(
                    f"{labels[k]}: missing `density_kg_m3`, needed by [load] `gravity_m_s2` "
                    "(a tube is never silently weightless)."
                )
    if problems:
        raise RobotFileError(source, problems)

    with warnings.catch_warnings():
        # Nesting was either checked above or declared idealised by the file.
        warnings.simplefilter("ignore", NestingWarning)
        robot = Robot(tubes)
    rotation = np.deg2rad(np.asarray(rotation if rotation is not None else np.zeros(n)))
    translation = 1e-3 * np.asarray(translation if translation is not None else np.zeros(n))
    violations = actuation_violations(robot, rotation, translation)
    if violations:
        raise RobotFileError(
            source,
            [
                f"[actuation] `translation_mm` = {(translation * 1e3).tolist()}: {v}"
                for v in violations
            ],
        )
    names = tuple(
        t["name"] if isinstance(t.get("name"), str) else f"tube {i}"
        for i, t in enumerate(tables, start=1)
    )
    return RobotFile(
        robot=robot,
        rotation=rotation,
        translation=translation,
        tube_names=names,
        name=data.get("name"),
        description=data.get("description"),
        path=path,
        **loads,
    )


# --------------------------------------------------------------------------------------
# Writing


def robot_to_dict(
    robot: Robot,
    *,
    rotation=None,
    translation=None,
    tube_names=None,
    name: str | None = None,
    description: str | None = None,
    tip_force=None,
    tip_moment=None,
    gravity=None,
) -> dict[str, Any]:
    """The dict a robot file parses to (mm, GPa, deg; the inverse of [`robot_from_dict`][]).

    **Arguments:**

    - `robot`: the [`Robot`][]; its precurvatures must be [`Straight`][], [`Arc`][],
      [`Helix`][] or [`Piecewise`][] (a user-defined smooth precurvature has no file form).
    - `rotation`, `translation`: an optional `[actuation]`, rad and m.
    - `tube_names`, `name`, `description`: optional labels.
    - `tip_force`, `tip_moment`, `gravity`: an optional `[load]` (N, N m, m/s^2, world frame).

    Tubes' densities are written where they are known (`density_kg_m3`). Tubes that could
    not physically nest get `idealised_nesting = true`.
    """
    if not isinstance(robot, Robot):
        raise TypeError(f"robot_to_dict: `robot` must be a cj.Robot; got {type(robot).__name__}.")
    n = robot.num_tubes
    if tube_names is not None and len(tube_names) != n:
        raise ValueError(f"robot_to_dict: `tube_names` needs {n} names; got {len(tube_names)}.")
    mm = lambda x: 1e3 * float(x)  # noqa: E731
    data: dict[str, Any] = {}
    if name is not None:
        data["name"] = str(name)
    if description is not None:
        data["description"] = str(description)
    ods = [float(t.outer_diameter) for t in robot.tubes]
    ids = [float(t.inner_diameter) for t in robot.tubes]
    if any(ods[k] > ids[k + 1] for k in range(n - 1)):
        data["idealised_nesting"] = True
    tubes = []
    for k, tube in enumerate(robot.tubes):
        table: dict[str, Any] = {}
        if tube_names is not None:
            table["name"] = str(tube_names[k])
        table["outer_diameter_mm"] = mm(tube.outer_diameter)
        table["inner_diameter_mm"] = mm(tube.inner_diameter)
        table["youngs_modulus_gpa"] = 1e-9 * float(tube.youngs_modulus)
        if tube.poisson_ratio is not None:
            table["poisson_ratio"] = float(tube.poisson_ratio)
        else:
            table["shear_modulus_gpa"] = 1e-9 * float(tube.shear_modulus_)
        table["length_mm"] = mm(tube.length)
        if tube.density is not None:
            table["density_kg_m3"] = float(tube.density)
        table["precurvature"] = _precurvature_table(tube.precurvature, k + 1)
        tubes.append(table)
    data["tube"] = tubes
    if rotation is not None or translation is not None:
        actuation = {}
        if rotation is not None:
            actuation["rotation_deg"] = [float(np.rad2deg(a)) for a in np.asarray(rotation)]
        if translation is not None:
            actuation["translation_mm"] = [mm(b) for b in np.asarray(translation)]
        data["actuation"] = actuation
    load = {
        key: [float(v) for v in np.asarray(value, dtype=float).reshape(3)]
        for key, value in (
            ("tip_force_n", tip_force),
            ("tip_moment_nm", tip_moment),
            ("gravity_m_s2", gravity),
        )
        if value is not None
    }
    if load:
        data["load"] = load
    return data


def _precurvature_table(prec: AbstractPrecurvature, index: int) -> dict[str, Any]:
    mm = lambda x: 1e3 * float(x)  # noqa: E731
    # Helix and Arc are Piecewise-like too: test the specific kinds first.
    if isinstance(prec, Straight):
        return {"kind": "straight"}
    if isinstance(prec, Arc):
        return {"kind": "arc", "start_mm": mm(prec.start), "curvature_per_m": float(prec.curvature)}
    if isinstance(prec, Helix):
        return {
            "kind": "helix",
            "start_mm": mm(prec.start),
            "curvature_per_m": float(prec.curvature),
            "torsion_per_m": float(prec.torsion),
        }
    if isinstance(prec, Piecewise):
        return {
            "kind": "piecewise",
            "starts_mm": [mm(x) for x in np.asarray(prec.starts)],
            "curvatures_per_m": [float(x) for x in np.asarray(prec.curvatures)],
            "torsions_per_m": [float(x) for x in np.asarray(prec.torsions)],
        }
    raise ValueError(
        f"robot_to_dict: tube {index}'s precurvature is a {type(prec).__name__}, which has no "
        "robot-file form (straight, arc, helix or piecewise)."
    )


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"save_robot: cannot write the non-finite number {value}.")
        # 15 significant digits drop the last-bit noise of unit conversions (0.92 rather
        # than 0.9200000000000002) and keep every number to 1e-15 relative; repr of the
        # result is valid TOML (1e-05, 0.92, 65.0).
        return repr(float(f"{value:.15g}"))
    if isinstance(value, str):
        # JSON's string escapes are a subset of TOML's basic strings.
        import json

        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"save_robot: cannot write a {type(value).__name__} to TOML.")


def robot_to_toml(data: Mapping[str, Any], *, comment: str | None = None) -> str:
    """TOML text for the dict of [`robot_to_dict`][] (tubes as `[[tube]]` tables)."""
    lines = [f"# {line}".rstrip() for line in (comment or "").splitlines()]
    if lines:
        lines.append("")
    for key in ("name", "description", "idealised_nesting"):
        if key in data:
            lines.append(f"{key} = {_toml_value(data[key])}")
    for table in data["tube"]:
        lines += ["", "[[tube]]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
    if "actuation" in data:
        lines += ["", "[actuation]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in data["actuation"].items()]
    if "load" in data:
        lines += ["", "[load]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in data["load"].items()]
    return "\n".join(lines) + "\n"


def save_robot(
    path: str | pathlib.Path,
    robot: Robot,
    *,
    rotation=None,
    translation=None,
    tube_names=None,
    name: str | None = None,
    description: str | None = None,
    comment: str | None = None,
    tip_force=None,
    tip_moment=None,
    gravity=None,
) -> None:
    """Write `robot` as a robot file ([`load_robot`][] reads it back to the same numbers).

    Arguments as [`robot_to_dict`][]; `comment` is written as `#` lines at the top (robot
    files ignore comments, so it can carry e.g. a calibration's report).
    """
    data = robot_to_dict(
        robot,
        rotation=rotation,
        translation=translation,
        tube_names=tube_names,
        name=name,
        description=description,
        tip_force=tip_force,
        tip_moment=tip_moment,
        gravity=gravity,
    )
    pathlib.Path(path).write_text(robot_to_toml(data, comment=comment))
