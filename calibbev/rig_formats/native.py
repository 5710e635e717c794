"""The native rig JSON (``rigs/*.json``, :class:`calibbev.rig.Rig`): lossless."""

from __future__ import annotations

from calibbev.errors import RigValidationError
from calibbev.rig import Rig
from calibbev.rig_formats._common import as_mapping, load_json

FMT = "calibbev"

__all__ = ["export_calibbev", "import_calibbev"]


def export_calibbev(rig: Rig, indent: int | None = 2) -> str:
    """``rig.to_json()`` plus a final newline."""
    return rig.to_json(indent=indent) + "\n"


def import_calibbev(text: str | bytes) -> Rig:
    """Parse and validate rig JSON: malformed JSON raises :class:`CorruptFileError`, an invalid rig
    :class:`RigValidationError` naming every bad field."""
    data = dict(as_mapping(load_json(text, FMT), FMT))
    try:
        return Rig.parse(data)
    except OverflowError:  # Rig's quaternion check squares the raw values, which overflows for |q| ~ 1e155 and up
        raise RigValidationError(f"invalid rig: {FMT}: a number is too large (float overflow)") from None
