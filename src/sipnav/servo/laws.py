"""In-plane laws by name: the method's IBVS, the image baselines, and your own.

The controller's in-plane slot (where IBVS, Eq. 6-8, sits) takes any object with the
:class:`~sipnav.servo.baselines.InPlaneLaw` face::

    law.update(features, now) -> LawOutput   # features: Stamped({class: (p (3,), p* (3,))} [m, probe frame]) or None
    law.reset() -> None

``features.value`` holds the anatomical feature map's matched points (Sec. II-E) and ``features.t`` the time the
frame was taken [s] (:func:`~sipnav.servo.types.check_stamp` refuses old ones); in a navigation the value also
carries the frame (``features.value.image``, (H, W) uint8: :class:`~sipnav.servo.baselines.ImageFeatures`). The twist a law returns is
probe-frame ``[vx, vy, vz, wx, wy, wz]`` [m/s, rad/s]; the controller keeps its in-plane part (x, z, rotation about
y), fuses it with A-SEE and the force loop (Eq. 10) and limits it. A law that cannot act (no features, stale or bad
input) returns ``LawOutput.invalid(reason)``: no motion is then made from it.

A law whose ``gains`` has a ``settle_tilt_deg`` waits, as IBVS does, while A-SEE brings a larger tilt back to the
normal; one without it acts at once.

A law is named by ``ControlSpec.image_law`` (and ``--law`` on ``experiment``, ``capture-range`` and ``baselines``):

- ``"ibvs"``, ``"photometric"``, ``"confidence"``: the built-in laws;
- ``"package.module:Name"`` or ``"path/to/file.py:Name"``: ``Name`` is called once per navigation with a
  :class:`LawContext` and returns the law (a class whose ``__init__`` takes the context, or a factory function).
  A ``needs_reference = True`` attribute on it asks for the reference SIP frame (``context.reference_image``).

:func:`register_law` adds a name for a factory in-process (e.g. from a package's ``__init__``).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["BUILTIN_LAWS", "LawContext", "law_needs_reference", "register_law", "resolve_law"]


@dataclass(frozen=True)
class LawContext:
    """What a law may be built from, once per navigation.

    Attributes
    ----------
    control: the navigation's :class:`~sipnav.nav.ControlSpec` (gains of the built-in laws).
    geometry: the image grid (:class:`~sipnav.sim.probe.ImageGeometry`: pixel <-> probe-frame mm).
    probe: the convex probe (:class:`~sipnav.sim.probe.ConvexProbe`), or None where unknown.
    fan_mask: ``(H, W)`` bool, the pixels inside the fan, or None where unknown.
    reference_image: ``(H, W)`` uint8, the SIP frame, for laws with ``needs_reference`` (else None).
    """

    control: object
    geometry: object
    probe: object | None = None
    fan_mask: np.ndarray | None = None
    reference_image: np.ndarray | None = None


def _ibvs(ctx: LawContext):
    from .ibvs import IBVS

    return IBVS(ctx.control.ibvs)


def _photometric(ctx: LawContext):
    from .baselines import PhotometricVS

    if ctx.reference_image is None or ctx.fan_mask is None:
        raise ValueError("image_law='photometric' needs the reference frame at the SIP and the fan")
    return PhotometricVS(ctx.reference_image, ctx.geometry, ctx.fan_mask, ctx.control.photometric)


def _confidence(ctx: LawContext):
    from .baselines import ConfidenceServo

    if ctx.probe is None or ctx.fan_mask is None:
        raise ValueError("image_law='confidence' needs the probe and the fan")
    return ConfidenceServo(ctx.geometry, ctx.probe, ctx.fan_mask, ctx.control.confidence)


_photometric.needs_reference = True

#: The built-in laws: the method's IBVS (Eq. 6-8) and the image baselines (:mod:`sipnav.servo.baselines`).
BUILTIN_LAWS: dict[str, Callable[[LawContext], object]] = {"ibvs": _ibvs, "photometric": _photometric,
                                                           "confidence": _confidence}
_REGISTERED: dict[str, Callable[[LawContext], object]] = {}


def register_law(name: str, factory: Callable[[LawContext], object]) -> None:
    """Name ``factory`` (``LawContext -> law``) for ``image_law`` / ``--law``; a built-in name cannot be taken."""
    if not isinstance(name, str) or not name or ":" in name:
        raise ValueError(f"register_law: name={name!r} must be a non-empty name without ':'")
    if name in BUILTIN_LAWS:
        raise ValueError(f"register_law: {name!r} is a built-in law")
    if not callable(factory):
        raise ValueError(f"register_law: factory={factory!r} is not callable")
    _REGISTERED[name] = factory


def _load(spec: str):
    where, _, attr = spec.rpartition(":")
    if not where or not attr:
        raise ValueError(f"image_law={spec!r}: expected a law name ({', '.join([*BUILTIN_LAWS, *_REGISTERED])}) or "
                         "'module:Name' / 'file.py:Name'")
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise ValueError(f"image_law={spec!r}: no such file {where!r}")
        name = f"sipnav_user_law_{abs(hash(str(path.resolve())))}"
        module = sys.modules.get(name)
        if module is None:
            loader = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(loader)
            try:
                loader.loader.exec_module(module)
            except Exception as exc:
                raise ValueError(f"image_law={spec!r}: {where!r} does not import ({type(exc).__name__}: {exc})") from exc
            sys.modules[name] = module
    else:
        try:
            module = importlib.import_module(where)
        except ImportError as exc:
            raise ValueError(f"image_law={spec!r}: module {where!r} does not import ({exc})") from exc
    factory = getattr(module, attr, None)
    if factory is None or not callable(factory):
        raise ValueError(f"image_law={spec!r}: {where!r} has no callable {attr!r}")
    return factory


def resolve_law(name: str) -> Callable[[LawContext], object]:
    """The factory an ``image_law`` names (a :class:`ValueError` naming it, and what was expected, otherwise)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"image_law={name!r}: expected a law name or 'module:Name'")
    if name in BUILTIN_LAWS:
        return BUILTIN_LAWS[name]
    if name in _REGISTERED:
        return _REGISTERED[name]
    return _load(name)


def law_needs_reference(name: str) -> bool:
    """Whether the law servoes to the reference SIP frame (its factory's ``needs_reference``)."""
    return bool(getattr(resolve_law(name), "needs_reference", False))
