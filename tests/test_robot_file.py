"""Robot files (TOML): the example files, and the messages for bad files."""

import pathlib
import textwrap
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_close

import cannula_jax as cj

EXAMPLES = pathlib.Path(__file__).parent.parent / "examples"

TUBE = """
[[tube]]
name = "{name}"
outer_diameter_mm = {od}
inner_diameter_mm = {id}
youngs_modulus_gpa = 65
poisson_ratio = 0.32
length_mm = {length}
"""


def write(tmp_path, text, name="robot.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def two_tubes(extra_inner="", extra="", inner_od=0.9):
    return (
        TUBE.format(name="inner", od=inner_od, id=0.7, length=200)
        + extra_inner
        + TUBE.format(name="outer", od=1.3, id=1.0, length=120)
        + extra
    )


def problems_of(path):
    with pytest.raises(cj.RobotFileError) as info:
        cj.load_robot(path)
    message = str(info.value)
    assert message.startswith(str(path)), message  # names the file
    return message, info.value.problems


def assert_tube_equal(tube, od, id_, E, G, length):
    assert_close("outer_diameter", tube.outer_diameter, od, atol=0, rtol=1e-15)
    assert_close("inner_diameter", tube.inner_diameter, id_, atol=0, rtol=1e-15)
    assert_close("youngs_modulus", tube.youngs_modulus, E, atol=0, rtol=1e-15)
    assert_close("shear_modulus", tube.shear_modulus, G, atol=0, rtol=1e-14)
    assert_close("length", tube.length, length, atol=0, rtol=1e-15)


def test_paper_robot_file_is_the_papers_robot():
    # Sec. IV: OD 2 mm, ID 1 mm, E = 50 GPa, nu = 0.3, 100 mm, quarter circles; Fig. 3 angles.
    f = cj.load_robot(EXAMPLES / "paper_robot.toml")
    assert f.robot.num_tubes == 3 and f.path == EXAMPLES / "paper_robot.toml"
    for tube in f.robot.tubes:
        assert_tube_equal(tube, 2e-3, 1e-3, 50e9, 50e9 / 2.6, 0.1)
        assert isinstance(tube.precurvature, cj.Arc)
        bend = tube.precurvature.curvature * tube.length
        assert_close("bend angle", bend, np.pi / 2, atol=1e-15)
        assert_close("start", tube.precurvature.start, 0.0, atol=0)
    assert_close("rotation", f.rotation, np.deg2rad([90.0, 60.0, -45.0]), atol=1e-15)
    assert_close("translation", f.translation, np.zeros(3), atol=0)


def test_robot_files_are_built_without_jax_programs():
    # Every eager JAX operation is a program of its own to trace and compile (or fetch from
    # the cache): about 10 ms each on every command-line call. A robot file's tubes are
    # built and checked in NumPy, and their leaves are still strongly typed JAX arrays;
    # tubes built from traced numbers keep the JAX path.
    import logging

    messages = []

    class Record(logging.Handler):
        def emit(self, record):
            messages.append(record.getMessage())

    handler = Record()
    # Programs compiled earlier in the process would not be logged again.
    jax.clear_caches()
    logging.getLogger("jax").addHandler(handler)
    try:
        with jax.log_compiles(True):
            f = cj.load_robot(EXAMPLES / "four_tube_helix.toml")
    finally:
        logging.getLogger("jax").removeHandler(handler)
    assert not [m for m in messages if m.startswith("Compiling")]
    for leaf in jax.tree.leaves(f.robot):
        assert isinstance(leaf, jax.Array) and leaf.dtype == jnp.float64 and not leaf.weak_type

    @jax.jit
    def stiffness(od):
        return cj.Tube(od, 0.5e-3, 60e9, 0.1, cj.Arc(10.0), poisson_ratio=0.3).bending_stiffness

    assert_close(
        "EI", stiffness(1e-3), 60e9 * np.pi / 64 * (1e-3**4 - 0.5e-3**4), atol=0, rtol=1e-12
    )
    with pytest.raises(ValueError, match="inner_diameter"):
        cj.Tube(1e-3, 2e-3, 60e9, 0.1, poisson_ratio=0.3)


def test_test_robot_file_is_the_published_test_robot():
    # OD/ID 0.92/0.80, 1.10/0.97, 1.40/1.20 mm; straight/curved 190/60, 120/80, 90/40 mm;
    # curvatures 25, 10 and 1/0.14 1/m (given as a 140 mm radius); E 65 GPa, nu 0.32.
    f = cj.load_robot(EXAMPLES / "test_robot.toml")
    assert f.tube_names == ("inner", "middle", "outer")
    geometry = [
        (0.92, 0.80, 190, 60, 25.0),
        (1.10, 0.97, 120, 80, 10.0),
        (1.40, 1.20, 90, 40, 1 / 0.14),
    ]
    for tube, (od, id_, straight, curved, kappa) in zip(f.robot.tubes, geometry):
        assert_tube_equal(
            tube, od * 1e-3, id_ * 1e-3, 65e9, 65e9 / 2.64, (straight + curved) * 1e-3
        )
        assert_close("curvature", tube.precurvature.curvature, kappa, atol=0, rtol=1e-14)
        assert_close("start", tube.precurvature.start, straight * 1e-3, atol=1e-15)
    assert_close("translation", f.translation, [-0.120, -0.100, -0.080], atol=1e-15)
    assert_close("rotation", f.rotation, np.zeros(3), atol=0)


def test_test_robot_file_solves_to_the_published_tip(test_robot):
    # The C++ implementation's reference configuration: tip (0, -55.709, 103.004) mm.
    f = cj.load_robot(EXAMPLES / "test_robot.toml")
    sol = cj.solve(f.robot, f.rotation, f.translation)
    assert_close("tip_position (mm)", sol.tip_position * 1e3, [0.0, -55.709, 103.004], atol=1e-3)


def test_four_tube_file_has_a_helix_piecewise_and_shear_modulus():
    f = cj.load_robot(EXAMPLES / "four_tube_helix.toml")
    tubes = f.robot.tubes
    assert len(tubes) == 4
    assert isinstance(tubes[0].precurvature, cj.Helix)
    assert_close("torsion", tubes[0].precurvature.torsion, 8.0, atol=0)
    assert isinstance(tubes[2].precurvature, cj.Piecewise)
    assert_close("starts", tubes[2].precurvature.starts, [0.120, 0.145, 0.160], atol=1e-15)
    assert_close("curvatures", tubes[2].precurvature.curvatures, [5.0, 0.0, 4.0], atol=0)
    assert_close("torsions", tubes[2].precurvature.torsions, [0.0, 0.0, 0.0], atol=0)
    assert_close("shear_modulus", tubes[2].shear_modulus, 22.5e9, atol=0)
    # The tubes nest: each OD fits the next ID.
    for inner, outer in zip(tubes, tubes[1:]):
        assert float(inner.outer_diameter) <= float(outer.inner_diameter)


def test_robot_from_dict_equals_the_file():
    path = EXAMPLES / "test_robot.toml"
    with open(path, "rb") as f:
        data = tomllib.load(f)
    from_dict = cj.robot_from_dict(data)
    from_file = cj.load_robot(path)
    assert from_dict.path is None and from_dict.name == from_file.name
    assert_close("translation", from_dict.translation, from_file.translation, atol=0)
    for a, b in zip(from_dict.robot.tubes, from_file.robot.tubes):
        assert_close("second_moment", a.second_moment, b.second_moment, atol=0)


def test_default_actuation_is_zero_and_kinds_parse(tmp_path):
    text = two_tubes(
        extra_inner='precurvature = { kind = "helix", curvature_per_m = 5, torsion_per_m = -2 }\n',
        extra='precurvature = { kind = "arc", radius_mm = 250, start_mm = 60 }\n',
    )
    f = cj.load_robot(write(tmp_path, text))
    assert_close("rotation", f.rotation, np.zeros(2), atol=0)
    assert_close("translation", f.translation, np.zeros(2), atol=0)
    assert_close("curvature from radius", f.robot.tubes[1].precurvature.curvature, 4.0, atol=1e-14)
    assert f.name is None and f.tube_names == ("inner", "outer")


def test_density_is_optional_and_read_in_kg_per_cubic_metre(tmp_path):
    # Only gravity needs it: `solve(..., gravity=...)` asks for `density_kg_m3` by name.
    f = cj.load_robot(write(tmp_path, two_tubes(extra_inner="density_kg_m3 = 6450\n")))
    assert_close("density", f.robot.tubes[0].density, 6450.0, atol=0)
    assert f.robot.tubes[1].density is None
    with pytest.raises(ValueError, match="tube 2 has none"):
        cj.solve(f.robot, np.zeros(2), gravity=np.array([0.0, -9.81, 0.0]))
    message, _ = problems_of(write(tmp_path, two_tubes(extra="density_kg_m3 = -1\n")))
    assert 'tube 2 ("outer"): `density_kg_m3`' in message and "positive density" in message


# -- errors: each names the file, the tube and the field, and says what is expected --


def test_malformed_toml_names_file_and_line(tmp_path):
    message, _ = problems_of(write(tmp_path, "[[tube]]\nouter_diameter_mm = \n"))
    assert "not valid TOML" in message and "line 2" in message


def test_unknown_key_gets_a_did_you_mean(tmp_path):
    text = two_tubes().replace("outer_diameter_mm = 1.3", "outer_diamter_mm = 1.3")
    message, problems = problems_of(write(tmp_path, text + "\n[actuaton]\n"))
    assert any(
        'tube 2 ("outer")' in p
        and "`outer_diamter_mm`" in p
        and "did you mean `outer_diameter_mm`" in p
        for p in problems
    ), message
    assert any("did you mean `actuation`" in p for p in problems), message
    # the misspelt key is not reported a second time as missing
    assert not any("missing `outer_diameter_mm`" in p for p in problems), message


def test_bad_values_are_named_with_what_is_expected(tmp_path):
    text = (
        two_tubes()
        .replace("youngs_modulus_gpa = 65", "youngs_modulus_gpa = -65", 1)
        .replace("length_mm = 120", 'length_mm = "120"')
        .replace("poisson_ratio = 0.32", "poisson_ratio = true", 1)
    )
    tail = text.rsplit("[[tube]]", 1)
    text = (
        tail[0] + "[[tube]]" + tail[1].replace("inner_diameter_mm = 1.0", "inner_diameter_mm = 1.5")
    )
    message, problems = problems_of(write(tmp_path, text))
    expected = [
        ('tube 1 ("inner")', "`youngs_modulus_gpa`", "positive Young's modulus in GPa"),
        ('tube 1 ("inner")', "`poisson_ratio`", "Poisson ratio in (-1, 0.5]"),
        ('tube 2 ("outer")', "`length_mm`", "positive length in mm"),
        ('tube 2 ("outer")', "`inner_diameter_mm`", "less than `outer_diameter_mm` = 1.3"),
    ]
    for tube, field, what in expected:
        assert any(tube in p and field in p and what in p for p in problems), (field, message)
    assert len(problems) == 4, message


def test_tubes_that_do_not_nest_are_rejected_unless_idealised(tmp_path):
    text = two_tubes(inner_od=1.2)  # inner OD 1.2 mm > outer ID 1.0 mm
    message, problems = problems_of(write(tmp_path, text))
    assert len(problems) == 1
    assert 'tube 1 ("inner")' in message and 'tube 2 ("outer")' in message
    assert "`outer_diameter_mm` = 1.2" in message and "`inner_diameter_mm` = 1" in message
    assert "idealised_nesting = true" in message
    # Declared idealised (as the paper does), it loads, without a NestingWarning
    # (pytest turns warnings into errors).
    cj.load_robot(write(tmp_path, "idealised_nesting = true\n" + text, "idealised.toml"))


def test_precurvature_problems(tmp_path):
    arc = (
        'precurvature = { kind = "arc", curvature_per_m = 5, torsion_per_m = 1, start_mm = 250 }\n'
    )
    helx = 'precurvature = { kind = "helx", curvature_per_m = 5 }\n'
    message, problems = problems_of(write(tmp_path, two_tubes(extra_inner=arc, extra=helx)))
    assert any(
        'tube 1 ("inner")' in p and "`torsion_per_m`" in p and 'belongs to kind "helix"' in p
        for p in problems
    ), message
    assert any(
        "`start_mm`" in p and "beyond the tube's end, `length_mm` = 200" in p for p in problems
    )
    assert any('tube 2 ("outer")' in p and 'did you mean "helix"' in p for p in problems), message
    loose = two_tubes(extra_inner="curvature_per_m = 5\n")
    message, problems = problems_of(write(tmp_path, loose, "loose.toml"))
    assert "go in the tube's `precurvature` table" in message


def test_material_needs_exactly_one_of_poisson_and_shear(tmp_path):
    text = two_tubes().replace(
        "poisson_ratio = 0.32", "poisson_ratio = 0.32\nshear_modulus_gpa = 25", 1
    )
    message, _ = problems_of(write(tmp_path, text))
    assert 'tube 1 ("inner")' in message and "exactly one of `poisson_ratio`" in message


def test_actuation_problems(tmp_path):
    count = two_tubes() + "[actuation]\nrotation_deg = [0, 10, 20]\n"
    message, _ = problems_of(write(tmp_path, count))
    assert "[actuation] `rotation_deg`: expected 2 numbers" in message and "got 3" in message
    order = two_tubes() + "[actuation]\ntranslation_mm = [-10, -50]\n"
    message, _ = problems_of(write(tmp_path, order, "order.toml"))
    assert "[actuation] `translation_mm`" in message and "must be <= that of tube 2" in message


def test_no_tubes(tmp_path):
    message, _ = problems_of(write(tmp_path, 'name = "nothing"\n'))
    assert "at least one `[[tube]]` table" in message


def test_load_table_and_densities(tmp_path):
    density = "density_kg_m3 = 6450\n"
    text = two_tubes(extra_inner=density, extra=density) + textwrap.dedent(
        """
        [load]
        tip_force_n = [0.0, 0.05, -0.01]
        tip_moment_nm = [0.0, 0.0, 0.001]
        gravity_m_s2 = [0.0, -9.81, 0.0]
        """
    )
    robot_file = cj.load_robot(write(tmp_path, text))
    assert_close("tip_force", robot_file.tip_force, [0.0, 0.05, -0.01], atol=0)
    assert_close("tip_moment", robot_file.tip_moment, [0.0, 0.0, 0.001], atol=0)
    assert_close("gravity", robot_file.gravity, [0.0, -9.81, 0.0], atol=0)
    assert set(robot_file.loads) == {"tip_force", "tip_moment", "gravity"}
    for tube in robot_file.robot.tubes:
        assert_close("density", tube.density, 6450.0, atol=0)
    # No [load]: no loads, densities optional.
    plain = cj.load_robot(write(tmp_path, two_tubes(), name="plain.toml"))
    assert plain.loads == {} and plain.robot.tubes[0].density is None


def test_gravity_needs_every_density(tmp_path):
    text = two_tubes(extra_inner="density_kg_m3 = 6450\n") + textwrap.dedent(
        """
        [load]
        gravity_m_s2 = [0, -9.81, 0]
        tip_forse_n = [0, 0, 0]
        """
    )
    message, problems = problems_of(write(tmp_path, text))
    assert any('tube 2 ("outer")' in p and "density_kg_m3" in p for p in problems), message
    assert any("did you mean `tip_force_n`" in p for p in problems), message
    # The same from Python: a ValueError naming the tube.
    robot = cj.load_robot(write(tmp_path, two_tubes(), name="no_density.toml")).robot
    with pytest.raises(ValueError, match="tube 1, tube 2 have none"):
        cj.solve(robot, np.zeros(2), np.array([-0.05, 0.0]), gravity=np.array([0, -9.81, 0]))


@pytest.mark.parametrize("name", ["paper_robot", "test_robot", "four_tube_helix"])
def test_robot_files_round_trip_through_save_robot(name, tmp_path):
    original = cj.load_robot(EXAMPLES / f"{name}.toml")
    path = tmp_path / "copy.toml"
    cj.save_robot(
        path,
        original.robot,
        rotation=original.rotation,
        translation=original.translation,
        tube_names=original.tube_names,
        name=original.name,
        description=original.description,
        comment="written by the round-trip test\nsecond line",
    )
    copy = cj.load_robot(path)
    assert copy.tube_names == original.tube_names and copy.name == original.name
    assert jax.tree.structure(copy.robot) == jax.tree.structure(original.robot)
    for a, b in zip(jax.tree.leaves(copy.robot), jax.tree.leaves(original.robot)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14)
    np.testing.assert_allclose(copy.rotation, original.rotation, rtol=1e-14)
    np.testing.assert_allclose(copy.translation, original.translation, rtol=1e-14)
    assert path.read_text().startswith("# written by the round-trip test\n# second line\n")
    # The dict form is what the file parses to.
    data = cj.robot_to_dict(original.robot, tube_names=original.tube_names)
    again = cj.robot_from_dict(data)
    for a, b in zip(jax.tree.leaves(again.robot), jax.tree.leaves(original.robot)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14)


def test_save_robot_refuses_a_smooth_precurvature(tmp_path):
    class Clothoid(cj.AbstractSmoothPrecurvature):
        rate: jax.Array
        jumps: jax.Array

        def __call__(self, sigma):
            return self.rate * sigma, jnp.zeros_like(sigma)

    tube = cj.Tube(
        1e-3, 0.5e-3, 50e9, 0.1, Clothoid(jnp.asarray(5.0), jnp.zeros(0)), poisson_ratio=0.3
    )
    with pytest.raises(ValueError, match="tube 1's precurvature is a Clothoid"):
        cj.save_robot(tmp_path / "x.toml", cj.Robot([tube]))


def test_densities_and_loads_round_trip_through_save_robot(tmp_path):
    density = "density_kg_m3 = 6450\n"
    original = cj.load_robot(write(tmp_path, two_tubes(extra_inner=density, extra=density)))
    path = tmp_path / "loaded.toml"
    cj.save_robot(
        path,
        original.robot,
        tip_force=[0.0, 0.05, -0.01],
        tip_moment=[0.0, 0.0, 0.001],
        gravity=[0.0, -9.81, 0.0],
    )
    copy = cj.load_robot(path)
    for tube in copy.robot.tubes:
        assert_close("density", tube.density, 6450.0, atol=0)
    assert_close("tip_force", copy.tip_force, [0.0, 0.05, -0.01], atol=0)
    assert_close("tip_moment", copy.tip_moment, [0.0, 0.0, 0.001], atol=0)
    assert_close("gravity", copy.gravity, [0.0, -9.81, 0.0], atol=0)
