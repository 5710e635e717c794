"""Import and export of rigs in external calibration formats (docs/RIG_FORMATS.md).

``export_rig(rig, fmt, **opts) -> str`` gives the file text and ``import_rig(text, fmt, **opts) -> Rig`` reads one;
``opts`` are the keyword arguments of the format's own ``export_*``/``import_*`` function (e.g. ``base_rig=`` for the
formats that only update an existing rig). Formats (:data:`FORMATS`):

=============  =========================================================  ======================================
name           file                                                       import needs
=============  =========================================================  ======================================
``calibbev``   the native rig JSON                                        nothing
``tf_static``  ROS 2 ``tf2_msgs/TFMessage`` as JSON                       ``sensor_types``, ``intrinsics`` hints
``urdf``       URDF ``<robot>`` with fixed joints (export only)           (no import)
``nuscenes``   ``{"sensor": [...], "calibrated_sensor": [...]}`` JSON     image sizes (default 1600x900)
``kalibr``     Kalibr ``camchain.yaml``                                   ``base_rig`` (anchors cam0)
``autoware``   Autoware ``sensor_kit_calibration.yaml``                   ``base_rig`` (types, intrinsics)
``koide``      koide3 direct_visual_lidar_calibration ``calib.json``      ``base_rig`` (the camera's pose)
=============  =========================================================  ======================================

Every import raises :mod:`calibbev.errors` exceptions only: :class:`CorruptFileError` for malformed JSON/YAML/text,
:class:`BadInputError` (with the place in the file) for missing keys, wrong types or lengths, non-unit quaternions,
unknown frames or cycles, :class:`UnsupportedFormatError` for unknown formats or camera models.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from calibbev.errors import BadInputError, UnsupportedFormatError
from calibbev.rig import Rig
from calibbev.rig_formats import autoware, kalibr, koide, native, nuscenes, tf_static, urdf
from calibbev.rig_formats.tf_static import rig_from_transforms, transforms_from_rig

__all__ = ["FORMATS", "RigFormat", "export_rig", "get_format", "import_rig", "rig_from_transforms",
           "transforms_from_rig"]


@dataclass(frozen=True)
class RigFormat:
    """One format: its name, writer, reader (None for export-only formats) and a one-line description."""

    name: str
    export: Callable[..., str]
    import_: Callable[..., Rig] | None
    description: str


_REGISTRY: dict[str, RigFormat] = {f.name: f for f in (
    RigFormat("calibbev", native.export_calibbev, native.import_calibbev, "native calibbev rig JSON"),
    RigFormat("tf_static", tf_static.export_tf_static, tf_static.import_tf_static,
              "ROS 2 /tf_static (tf2_msgs/TFMessage) as JSON"),
    RigFormat("urdf", urdf.export_urdf, None, "URDF robot with fixed joints (export only)"),
    RigFormat("nuscenes", nuscenes.export_nuscenes, nuscenes.import_nuscenes,
              "nuScenes sensor + calibrated_sensor records as JSON"),
    RigFormat("kalibr", kalibr.export_kalibr, kalibr.import_kalibr, "Kalibr camchain.yaml (cameras only)"),
    RigFormat("autoware", autoware.export_autoware, autoware.import_autoware,
              "Autoware sensor_kit_calibration.yaml"),
    RigFormat("koide", koide.export_koide, koide.import_koide,
              "koide3 direct_visual_lidar_calibration calib.json (one camera, one LiDAR)"),
)}

#: The format names, in a fixed order.
FORMATS: tuple[str, ...] = tuple(_REGISTRY)


def get_format(fmt: str) -> RigFormat:
    """The :class:`RigFormat` named ``fmt``; :class:`UnsupportedFormatError` listing the known names otherwise."""
    try:
        return _REGISTRY[fmt]
    except (KeyError, TypeError):
        raise UnsupportedFormatError(f"unknown rig format {fmt!r} (known: {', '.join(FORMATS)})") from None


def export_rig(rig: Rig, fmt: str, **opts: Any) -> str:
    """The text of ``rig`` in format ``fmt``; ``opts`` go to the format's export function."""
    if not isinstance(rig, Rig):
        raise BadInputError(f"export_rig needs a calibbev Rig, got {type(rig).__name__}")
    writer = get_format(fmt).export
    _check_options(writer, f"{fmt} export", rig, **opts)
    return writer(rig, **opts)


def import_rig(text: str | bytes, fmt: str, **opts: Any) -> Rig:
    """A rig read from ``text`` in format ``fmt``; ``opts`` go to the format's import function. Export-only formats
    raise :class:`UnsupportedFormatError`."""
    reader = get_format(fmt).import_
    if reader is None:
        readable = ", ".join(name for name, f in _REGISTRY.items() if f.import_ is not None)
        raise UnsupportedFormatError(f"rig format {fmt!r} is export-only (importable: {readable})")
    _check_options(reader, f"{fmt} import", text, **opts)
    return reader(text, **opts)


def _check_options(fn: Callable[..., Any], what: str, *args: Any, **opts: Any) -> None:
    """Turn an unknown or missing option into a :class:`BadInputError` that lists the accepted ones."""
    sig = inspect.signature(fn)
    try:
        sig.bind(*args, **opts)
    except TypeError as exc:
        accepted = ", ".join(list(sig.parameters)[1:]) or "none"
        raise BadInputError(f"{what}: {exc} (options: {accepted})") from None
