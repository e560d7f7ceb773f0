"""Virtual subjects: the anatomy of a chest as data.

A :class:`Subject` is a frozen, validated description of one chest (phantom or
human). Subjects live in TOML files, one table per subject::

    [human1]
    bmi = 26.2
    chest_wall_thickness_mm = 16.0
    rib_spacing_mm = 32.0
    ...

:func:`load_subjects` reads such a file (the packaged one by default) and
raises :class:`SubjectError` (a ``ValueError``) naming the subject, the key and
the value for unknown keys, wrong types and physically impossible values.
Lengths are in millimetres in the file and in these dataclasses (the suffix
says so); the world converts to metres where poses are involved.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

__all__ = ["Subject", "SubjectError", "load_subjects", "default_subjects_path", "get_subject"]


class SubjectError(ValueError):
    """A subject description is malformed or physically impossible."""


@dataclass(frozen=True)
class Subject:
    """Anatomy, tissue and image-appearance parameters of one virtual chest.

    Geometry (chest frame, see :mod:`sipnav.frames`): ribs run along ``v``
    (lateral) and are spaced along ``u`` (cranio-caudal), centred at
    ``u = (k + 1/2) * rib_spacing_mm`` so the SIP (``u = 0``) lies in the middle
    of an intercostal space. Depths are measured along the outward normal from
    the undeformed skin.

    Attributes
    ----------
    name: identifier used on the command line.
    bmi: body-mass index [kg/m^2] (documentary; drives nothing by itself).
    chest_wall_thickness_mm: skin to the ribs' superficial surface.
    rib_spacing_mm: centre-to-centre distance of consecutive ribs (``d_rib``).
    rib_width_mm: rib cross-section extent along ``u``.
    rib_thickness_mm: rib cross-section extent in depth.
    pleura_gap_mm: pleural line depth below the ribs' deep surface.
    rib_shadow: acoustic shadow strength in [0, 1]; 1 blocks everything below a rib.
    rib_echo: brightness of the rib's superficial surface (relative to soft tissue = 1).
    pleura_echo: brightness of the pleural line.
    soft_tissue_echo: mean echogenicity of the chest wall.
    lung_echo: brightness of the lung's reverberation haze below the pleura.
    a_line_strength: first A-line brightness relative to the pleural line.
    b_lines_mm: ``u`` positions of B-lines at the pleura (they slide with the lung).
    skin_radius_cc_mm: skin curvature radius along ``u`` (convex: > 0).
    skin_radius_lat_mm: skin curvature radius along ``v``.
    skin_twist_deg_per_cm: change of the lateral skin slope per cm along ``u``
        (makes an in-plane move change the out-of-plane normal).
    breathing_amplitude_mm: peak-to-peak rise of skin and ribs.
    breathing_rate_hz: breathing frequency.
    pleura_slide_mm: amplitude of the lung sliding along ``u``.
    attenuation_db_cm_mhz: soft-tissue attenuation.
    tissue_stiffness: contact stiffness [N / mm^1.5]; force is this times the
        face-averaged indentation^1.5.
    dynamic_range_db: log-compression dynamic range (lower = more contrast).
    gain_db: overall receive gain.
    fat_fraction: part of the chest wall above the muscle that is (hypoechoic) fat.
    pleura_irregularity_mm: how far the pleural line's depth wanders along the lung.
    comet_tails_per_cm: short vertical reverberation artefacts from the pleura, per cm of it.
    """

    name: str
    bmi: float
    chest_wall_thickness_mm: float
    rib_spacing_mm: float
    rib_width_mm: float = 15.0
    rib_thickness_mm: float = 7.0
    pleura_gap_mm: float = 0.5
    rib_shadow: float = 0.92
    rib_echo: float = 6.0
    pleura_echo: float = 9.0
    soft_tissue_echo: float = 1.0
    lung_echo: float = 0.75
    a_line_strength: float = 0.12
    b_lines_mm: tuple[float, ...] = ()
    skin_radius_cc_mm: float = 250.0
    skin_radius_lat_mm: float = 180.0
    skin_twist_deg_per_cm: float = 1.5
    breathing_amplitude_mm: float = 2.0
    breathing_rate_hz: float = 0.25
    pleura_slide_mm: float = 1.5
    attenuation_db_cm_mhz: float = 0.6
    tissue_stiffness: float = 1.2
    dynamic_range_db: float = 55.0
    gain_db: float = 0.0
    fat_fraction: float = 0.35
    pleura_irregularity_mm: float = 0.35
    comet_tails_per_cm: float = 0.3
    description: str = ""

    def __post_init__(self) -> None:
        positive = [
            "chest_wall_thickness_mm",
            "rib_spacing_mm",
            "rib_width_mm",
            "rib_thickness_mm",
            "skin_radius_cc_mm",
            "skin_radius_lat_mm",
            "tissue_stiffness",
            "dynamic_range_db",
            "breathing_rate_hz",
            "bmi",
        ]
        for key in positive:
            value = getattr(self, key)
            if not math.isfinite(value) or value <= 0:
                raise SubjectError(f"subject {self.name!r}: {key}={value!r} must be a finite number > 0")
        non_negative = [
            "pleura_gap_mm",
            "rib_echo",
            "pleura_echo",
            "soft_tissue_echo",
            "lung_echo",
            "a_line_strength",
            "breathing_amplitude_mm",
            "pleura_slide_mm",
            "attenuation_db_cm_mhz",
            "pleura_irregularity_mm",
            "comet_tails_per_cm",
        ]
        if not 0.0 <= self.fat_fraction < 1.0:
            raise SubjectError(f"subject {self.name!r}: fat_fraction={self.fat_fraction!r} must lie in [0, 1)")
        for key in non_negative:
            value = getattr(self, key)
            if not math.isfinite(value) or value < 0:
                raise SubjectError(f"subject {self.name!r}: {key}={value!r} must be a finite number >= 0")
        if not 0.0 <= self.rib_shadow <= 1.0:
            raise SubjectError(f"subject {self.name!r}: rib_shadow={self.rib_shadow!r} must lie in [0, 1]")
        if self.rib_spacing_mm <= self.rib_width_mm:
            raise SubjectError(
                f"subject {self.name!r}: rib_spacing_mm={self.rib_spacing_mm!r} must exceed "
                f"rib_width_mm={self.rib_width_mm!r} (ribs would overlap)"
            )
        if not math.isfinite(self.skin_twist_deg_per_cm) or not math.isfinite(self.gain_db):
            raise SubjectError(f"subject {self.name!r}: skin_twist_deg_per_cm and gain_db must be finite")
        if self.pleura_depth_mm > 80.0:
            raise SubjectError(
                f"subject {self.name!r}: pleura at {self.pleura_depth_mm:.1f} mm is deeper than a lung "
                "ultrasound view can show (expected < 80 mm)"
            )

    @property
    def rib_centre_depth_mm(self) -> float:
        """Depth of the rib cross-section centre below the skin."""
        return self.chest_wall_thickness_mm + 0.5 * self.rib_thickness_mm

    @property
    def pleura_depth_mm(self) -> float:
        """Depth of the pleural line below the undeformed skin."""
        return self.chest_wall_thickness_mm + self.rib_thickness_mm + self.pleura_gap_mm

    def replace(self, **changes: Any) -> "Subject":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


_FIELD_TYPES = {f.name: f.type for f in fields(Subject)}


def _coerce(subject: str, key: str, value: Any) -> Any:
    expected = _FIELD_TYPES[key]
    if expected == "str":
        if not isinstance(value, str):
            raise SubjectError(f"subject {subject!r}: {key}={value!r} must be a string")
        return value
    if expected == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SubjectError(f"subject {subject!r}: {key}={value!r} must be a number")
        return float(value)
    if expected == "tuple[float, ...]":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise SubjectError(f"subject {subject!r}: {key}={value!r} must be a list of numbers")
        return tuple(float(v) for v in value)
    raise AssertionError(f"unhandled field type {expected}")  # pragma: no cover - programming error


def subjects_from_dict(data: dict[str, Any], source: str = "<dict>") -> dict[str, Subject]:
    """Build subjects from a parsed TOML mapping ``{name: {key: value}}``."""
    if not data:
        raise SubjectError(f"{source}: no subjects defined")
    out: dict[str, Subject] = {}
    for name, table in data.items():
        if not isinstance(table, dict):
            raise SubjectError(f"{source}: entry {name!r} must be a table of subject parameters, got {table!r}")
        unknown = sorted(set(table) - set(_FIELD_TYPES) - {"name"})
        if unknown:
            raise SubjectError(
                f"{source}: subject {name!r} has unknown key(s) {unknown}; known keys: {sorted(_FIELD_TYPES)}"
            )
        kwargs = {k: _coerce(name, k, v) for k, v in table.items() if k != "name"}
        for required in ("bmi", "chest_wall_thickness_mm", "rib_spacing_mm"):
            if required not in kwargs:
                raise SubjectError(f"{source}: subject {name!r} is missing required key {required!r}")
        out[name] = Subject(name=name, **kwargs)
    return out


def default_subjects_path() -> Path:
    """Path of the packaged subjects file (phantom + five humans)."""
    return Path(str(resources.files("sipnav") / "data" / "subjects.toml"))


def load_subjects(path: str | Path | None = None) -> dict[str, Subject]:
    """Read a TOML file of named subjects (the packaged one when ``path`` is None)."""
    path = Path(path) if path is not None else default_subjects_path()
    if not path.is_file():
        raise SubjectError(f"subjects file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SubjectError(f"subjects file {str(path)!r} is not valid TOML: {exc}") from exc
    if not data:
        raise SubjectError(f"subjects file {str(path)!r} is empty: expected [name] tables of subjects")
    return subjects_from_dict(data, source=str(path))


def get_subject(name: str, path: str | Path | None = None) -> Subject:
    """One subject by name from a subjects file (the packaged one by default)."""
    subjects = load_subjects(path)
    if name not in subjects:
        raise SubjectError(f"subject={name!r} not found; available: {sorted(subjects)}")
    return subjects[name]

