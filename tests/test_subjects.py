"""Subject files: the packaged set and every kind of bad input."""

import pytest

from sipnav.sim import Subject, SubjectError, load_subjects


def test_packaged_subjects_span_the_paper():
    subjects = load_subjects()
    humans = [s for n, s in subjects.items() if n.startswith("human")]
    assert "phantom" in subjects and len(humans) == 5
    assert len([n for n in subjects if n.startswith("train")]) == 4  # LUS-Net training subjects
    assert min(s.bmi for s in humans) == pytest.approx(22.7) and max(s.bmi for s in humans) == pytest.approx(26.8)
    spacings = sorted(s.rib_spacing_mm for s in humans)
    assert spacings[0] == 28.0 and spacings[-1] == 35.0
    assert all(not s.b_lines_mm for s in humans) and subjects["phantom"].b_lines_mm
    assert subjects["phantom"].rib_shadow < min(s.rib_shadow for s in humans)
    thick = max(humans, key=lambda s: s.chest_wall_thickness_mm)
    assert thick.name == "human2"


def _write(tmp_path, text):
    p = tmp_path / "subjects.toml"
    p.write_text(text)
    return p


GOOD = "bmi = 24.0\nchest_wall_thickness_mm = 15.0\nrib_spacing_mm = 30.0\n"


@pytest.mark.parametrize(
    "extra, match",
    [
        ("rib_colour = 3\n", "unknown key"),
        ("rib_thickness_mm = -2.0\n", "rib_thickness_mm=-2.0"),
        ("rib_width_mm = 31.0\n", "must exceed rib_width_mm"),
        ("rib_shadow = 1.5\n", "rib_shadow=1.5"),
        ("tissue_stiffness = 'soft'\n", "must be a number"),
        ("b_lines_mm = 3\n", "list of numbers"),
        ("breathing_amplitude_mm = -1.0\n", "breathing_amplitude_mm"),
    ],
)
def test_bad_subject_values_are_clear_errors(tmp_path, extra, match):
    with pytest.raises(SubjectError, match=match) as info:
        load_subjects(_write(tmp_path, "[bad]\n" + GOOD + extra))
    assert "'bad'" in str(info.value)


def test_negative_chest_wall_is_an_error(tmp_path):
    text = "[bad]\nbmi = 24.0\nchest_wall_thickness_mm = -15.0\nrib_spacing_mm = 30.0\n"
    with pytest.raises(SubjectError, match="chest_wall_thickness_mm=-15.0"):
        load_subjects(_write(tmp_path, text))


def test_missing_required_key_invalid_toml_and_missing_file(tmp_path):
    with pytest.raises(SubjectError, match="missing required key 'rib_spacing_mm'"):
        load_subjects(_write(tmp_path, "[bad]\nbmi = 24.0\nchest_wall_thickness_mm = 15.0\n"))
    with pytest.raises(SubjectError, match="not valid TOML"):
        load_subjects(_write(tmp_path, "[bad\n"))
    with pytest.raises(SubjectError, match="does not exist"):
        load_subjects(tmp_path / "nope.toml")
    with pytest.raises(SubjectError, match="must be a table"):
        load_subjects(_write(tmp_path, "bad = 3\n"))


def test_good_file_loads(tmp_path):
    subjects = load_subjects(_write(tmp_path, "[ok]\n" + GOOD))
    assert isinstance(subjects["ok"], Subject) and subjects["ok"].rib_spacing_mm == 30.0
