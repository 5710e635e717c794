"""Frames uploaded as files (multipart ``POST /v1/calibration-jobs:frames``): validation before the job is queued.

Each file is named ``<sensor_id>__<frame_index>[__<stamp_ns>].<ext>`` (as in a frame folder,
:mod:`calibbev.data.files`). Every file is decoded (``decode_image_bytes`` / ``decode_cloud_bytes`` with
``on_nonfinite="error"``) and checked against the rig *before* the job is queued. Files are then stored under the
job's folder by generated names (``000000.png``...) with the library's ``manifest.json``
(:class:`calibbev.data.files.FrameManifest`, with each file's SHA-256): sensor ids may contain ``/`` or ``..`` (the
rig schema allows both), so they never become part of a path. The job reads the folder back as any frame folder
(``calibbev.engine.FolderSource``), which checks the hashes.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from calibbev.data.files import (
    CLOUD_EXTENSIONS,
    IMAGE_EXTENSIONS,
    MANIFEST_NAME,
    DecodeLimits,
    FrameManifest,
    FrameManifestEntry,
    decode_cloud_bytes,
    decode_image_bytes,
    parse_frame_file_name,
)
from calibbev.errors import BadInputError, InsufficientDataError, LimitExceededError
from calibbev.rig import Rig

MANIFEST = MANIFEST_NAME


def _ext(name: str) -> str:
    low = name.lower()
    if low.endswith(".pcd.bin"):
        return ".bin"
    for ext in (*IMAGE_EXTENSIONS, *CLOUD_EXTENSIONS):
        if low.endswith(ext):
            return ext
    return Path(low).suffix


class FrameFilesValidator:
    """Checks uploaded frame files one by one (bounded memory) and collects their manifest entries."""

    def __init__(self, rig: Rig, limits: DecodeLimits, point_fields: int, max_frames: int, max_files: int) -> None:
        self.rig = rig
        self.limits = limits
        self.point_fields = point_fields
        self.max_frames = max_frames
        self.max_files = max_files
        self.kinds = {s.id: s.type for s in rig.sensors}
        self.entries: list[FrameManifestEntry] = []
        self._seen: dict[tuple[int, str], str] = {}

    def add(self, name: str | None, data: bytes) -> tuple[FrameManifestEntry, bytes]:
        """Validate one file; returns its entry (with a generated file name) and the bytes to store."""
        if not name:
            raise BadInputError("a file part has no filename; name files '<sensor_id>__<frame_index>.<ext>'")
        if "/" in name or "\\" in name or name.startswith("."):
            raise BadInputError(f"{name!r}: file names must be plain names, not paths")
        if len(self.entries) >= self.max_files:
            raise LimitExceededError(f"more than {self.max_files} files in one request (CALIBBEV_MAX_FILES_PER_JOB)")
        sid, idx, stamp = parse_frame_file_name(name, list(self.kinds))
        ext = _ext(name)
        is_image = ext in IMAGE_EXTENSIONS
        if (self.kinds[sid] == "camera") != is_image:
            want = "an image (.png/.jpg)" if self.kinds[sid] == "camera" else "a cloud (.bin/.npy/.pcd)"
            raise BadInputError(f"{name}: sensor {sid!r} is a {self.kinds[sid]}, expected {want}")
        if (idx, sid) in self._seen:
            raise BadInputError(f"{name}: frame {idx} already has {self._seen[(idx, sid)]} for {sid!r}")
        if is_image:
            img = decode_image_bytes(data, name, self.limits)
            intr = self.rig.sensor(sid).intrinsics
            assert intr is not None
            if (img.shape[1], img.shape[0]) != (intr.width, intr.height):
                raise BadInputError(f"{name}: image is {img.shape[1]}x{img.shape[0]}, camera {sid!r} of the rig is "
                                    f"{intr.width}x{intr.height}")
        else:
            decode_cloud_bytes(data, name, point_fields=self.point_fields, on_nonfinite="error", limits=self.limits)
        self._seen[(idx, sid)] = name
        entry = FrameManifestEntry(file=f"{len(self.entries):06d}{ext}", sensor_id=sid, frame_index=idx,
                                   stamp_ns=stamp, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
        self.entries.append(entry)
        frames = {e.frame_index for e in self.entries}
        if len(frames) > self.max_frames:
            raise LimitExceededError(f"more than {self.max_frames} frames in one request "
                                     "(CALIBBEV_MAX_FRAMES_PER_JOB)")
        return entry, data

    def finish(self, lidar_ids: list[str] | None) -> None:
        """Every frame needs a cloud of each LiDAR to calibrate and at least one image."""
        if not self.entries:
            raise InsufficientDataError("no frame files: send image and cloud files named "
                                        "'<sensor_id>__<frame_index>.<ext>'")
        lidars = lidar_ids or [s.id for s in self.rig.lidars]
        by_frame: dict[int, set[str]] = {}
        for e in self.entries:
            by_frame.setdefault(e.frame_index, set()).add(e.sensor_id)
        cams = {s.id for s in self.rig.cameras}
        for idx, sensors in sorted(by_frame.items()):
            missing = [lid for lid in lidars if lid not in sensors]
            if missing:
                raise InsufficientDataError(f"frame {idx} has no cloud for LiDAR {', '.join(missing)}")
            if not sensors & cams:
                raise InsufficientDataError(f"frame {idx} has no camera image")

    def manifest(self) -> FrameManifest:
        return FrameManifest(point_fields=self.point_fields, files=self.entries)  # type: ignore[arg-type]

    def request_digest(self) -> list[tuple[str, int, int, str]]:
        return sorted((e.sensor_id, e.frame_index, e.stamp_ns, e.sha256) for e in self.entries)
