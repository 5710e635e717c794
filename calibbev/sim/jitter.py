"""Rig variations for training: perturbed copies of a rig, so a model is not tied to one sensor placement."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calibbev.errors import BadInputError
from calibbev.geometry import axis_angle_to_matrix, make_se3
from calibbev.rig import Extrinsic, Rig


def jitter_rig(
    rig: Rig, rng: np.random.Generator, *, placement_m: float = 0.05, angle_deg: float = 1.0,
    focal_frac: float = 0.03, principal_frac: float = 0.02, jitter_lidars: bool = True,
) -> Rig:
    """A valid copy of ``rig`` with every sensor's mounting and every camera's intrinsics perturbed.

    * translation: each axis of ``parent_T_sensor``'s translation moves by ``U(-placement_m, placement_m)``;
    * rotation: the sensor turns (in its parent frame) by ``U(0, angle_deg)`` about a uniformly random axis, so the
      geodesic angle between old and new orientation is at most ``angle_deg``;
    * focal length: ``fx`` and ``fy`` scale by the same factor ``1 + U(-focal_frac, focal_frac)`` (square pixels stay
      square);
    * principal point: ``cx += U(-1, 1) * principal_frac * width`` and likewise ``cy`` with the height.

    LiDARs are moved too unless ``jitter_lidars`` is False. The result records the bounds in
    ``metadata["jitter"]``.
    """
    for name, v in (("placement_m", placement_m), ("angle_deg", angle_deg), ("focal_frac", focal_frac),
                    ("principal_frac", principal_frac)):
        if not (math.isfinite(v) and v >= 0):
            raise BadInputError(f"jitter_rig: {name} must be a finite value >= 0, got {v}")
    if focal_frac >= 0.5 or principal_frac >= 0.25:
        raise BadInputError(f"jitter_rig: focal_frac must be < 0.5 and principal_frac < 0.25, got {focal_frac}, "
                            f"{principal_frac}")
    data: dict[str, Any] = rig.to_dict()
    sensors = []
    for s in rig.sensors:
        sd = s.model_dump(mode="json", exclude_none=True)
        if s.type == "camera" or jitter_lidars:
            T = s.extrinsic.parent_T_sensor
            axis = rng.normal(size=3)
            axis /= max(np.linalg.norm(axis), 1e-12)
            angle = math.radians(angle_deg) * float(rng.uniform(0.0, 1.0))
            dR = axis_angle_to_matrix(axis * angle)
            dt = rng.uniform(-placement_m, placement_m, size=3)
            T_new = make_se3(dR @ T[:3, :3], T[:3, 3] + dt)
            sd["extrinsic"] = Extrinsic.from_matrix(s.extrinsic.parent, T_new, s.extrinsic.source).model_dump(
                mode="json")
        if s.intrinsics is not None:
            it = s.intrinsics
            f = 1.0 + float(rng.uniform(-focal_frac, focal_frac))
            sd["intrinsics"] = {
                **sd["intrinsics"], "fx": it.fx * f, "fy": it.fy * f,
                "cx": it.cx + float(rng.uniform(-1, 1)) * principal_frac * it.width,
                "cy": it.cy + float(rng.uniform(-1, 1)) * principal_frac * it.height,
            }
        sensors.append(sd)
    data["sensors"] = sensors
    data["metadata"] = {**data.get("metadata", {}), "jitter": {
        "placement_m": placement_m, "angle_deg": angle_deg, "focal_frac": focal_frac,
        "principal_frac": principal_frac, "jitter_lidars": jitter_lidars}}
    return Rig.parse(data)
