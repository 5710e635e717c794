"""Draft a :class:`~calibbev.rig.Rig` from what a log carries: camera infos, static transforms and sensor topics.

* **Cameras**: every image topic whose camera can be paired with a ``CameraInfo`` / ``foxglove.CameraCalibration``
  (same ``frame_id``, else the info topic's namespace is a prefix of the image topic) gives a camera with those
  intrinsics. Image topics without camera info are left out (noted), since a rig camera needs intrinsics.
* **LiDARs**: every point-cloud topic (``PointCloud2`` / ``foxglove.PointCloud``), with its first message's frame_id.
* **Extrinsics**: ``/tf_static`` (``tf2_msgs/TFMessage``, or ``foxglove.FrameTransform(s)`` on a topic ending in
  ``tf_static``). The root of the tree that holds the sensors is the rig's ``base_frame``; frames between the root and
  a sensor become ``frames`` (:class:`~calibbev.rig.StaticFrame`) entries so the tree keeps its shape. A sensor frame
  that is not in the tree, or sensors in two disconnected trees, raise :class:`InsufficientDataError` naming them.

Sensor ids come from topics: the first path component when that is unique (``/cam_front/image/compressed`` ->
``cam_front``), else the topic path without its well-known suffixes (``/camera/left/image_raw`` -> ``camera_left``).
Notes on what was left out land in ``rig.metadata["draft_notes"]``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibbev.data.mcap_decode import (
    SUPPORTED_ENCODINGS,
    CameraInfoMessage,
    CloudMessage,
    ImageMessage,
    McapLimits,
    TransformsMessage,
    is_static_tf_topic,
)
from calibbev.data.mcap_log import McapLog, open_log
from calibbev.errors import InsufficientDataError, RigValidationError
from calibbev.rig import Extrinsic, Intrinsics, Rig

_SUFFIXES = {"image", "image_raw", "image_rect", "image_rect_color", "image_color", "compressed", "points",
             "pointcloud", "point_cloud", "cloud", "camera_info", "raw", "color", "rgb", "data"}
_FRAME_RE = re.compile(r"^[A-Za-z0-9_./\-]+$")


def _ns(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def _sensor_ids(topics: list[str]) -> dict[str, str]:
    """topic -> sensor id (unique, valid FrameId)."""
    def clean(parts: list[str]) -> str:
        text = "_".join(p for p in parts if p) or "sensor"
        return re.sub(r"[^A-Za-z0-9_.\-]", "_", text)

    firsts = [t.strip("/").split("/")[0] for t in topics]
    out: dict[str, str] = {}
    used: set[str] = set()
    for t, first in zip(topics, firsts, strict=True):
        if firsts.count(first) == 1 and first:
            cand = clean([first])
        else:
            parts = [p for p in t.strip("/").split("/")]
            while len(parts) > 1 and parts[-1] in _SUFFIXES:
                parts.pop()
            cand = clean(parts)
        base, k = cand, 2
        while cand in used:
            cand, k = f"{base}_{k}", k + 1
        used.add(cand)
        out[t] = cand
    return out


def intrinsics_from_camera_info(info: CameraInfoMessage) -> tuple[Intrinsics | None, str | None]:
    """Rig intrinsics from a camera info, or ``(None, reason)`` when they cannot be represented."""
    K = info.K
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        return None, f"camera info on {info.topic} is uncalibrated (K = {K.ravel().tolist()})"
    if info.width <= 0 or info.height <= 0:
        return None, f"camera info on {info.topic} has image size {info.width}x{info.height}"
    model = (info.distortion_model or "").lower()
    D = [float(d) for d in info.D]
    if not D or not any(D):
        dm, D = "none", []
    elif model in ("plumb_bob", "rational_polynomial") and len(D) in (4, 5, 8):
        dm = "plumb_bob"
    elif model in ("equidistant", "kannala_brandt", "fisheye") and len(D) >= 4 and not any(D[4:]):
        dm, D = "equidistant", D[:4]
    else:
        return None, (f"camera info on {info.topic}: distortion model {info.distortion_model!r} with {len(D)} "
                      "coefficients is not representable in a rig (plumb_bob 4/5/8, equidistant 4)")
    try:
        intr = Intrinsics(width=info.width, height=info.height, fx=float(K[0, 0]), fy=float(K[1, 1]),
                          cx=float(K[0, 2]), cy=float(K[1, 2]), distortion_model=dm, D=D)
    except Exception as exc:  # pydantic ValidationError: report, do not crash the draft
        return None, f"camera info on {info.topic}: {exc}"
    return intr, None


@dataclass
class _Seen:
    images: dict[str, ImageMessage]
    infos: dict[str, CameraInfoMessage]
    clouds: dict[str, CloudMessage]
    edges: dict[str, tuple[str, np.ndarray]]  # child -> (parent, parent_T_child)
    notes: list[str]


def _collect(log: McapLog) -> _Seen:
    inv = log.inventory()
    seen = _Seen({}, {}, {}, {}, [])
    readable = set()
    for t in inv.topics:
        if t.kind is None:
            continue
        if t.schema_encoding in SUPPORTED_ENCODINGS.get(t.message_encoding, ()):
            readable.add(t.name)
        else:
            seen.notes.append(f"{t.name} ({t.schema}) is in {t.message_encoding!r}/{t.schema_encoding!r}, which is "
                              "not decoded: left out")
    image_topics = {t.name for t in inv.topics_of_kind("image") if t.count and t.name in readable}
    info_topics = {t.name for t in inv.topics_of_kind("camera_info") if t.count and t.name in readable}
    cloud_topics = {t.name for t in inv.topics_of_kind("cloud") if t.count and t.name in readable}
    tf_topics = {t.name for t in inv.topics_of_kind("tf") if is_static_tf_topic(t.name) and t.name in readable}
    tf_left = sum(t.count for t in inv.topics if t.name in tf_topics)
    firsts = image_topics | info_topics | cloud_topics
    errors: list[str] = []
    if not firsts and not tf_topics:
        return seen
    for _, ch, _, d in log.iter_decoded(firsts | tf_topics, notes=seen.notes,
                                        on_error=lambda topic, exc: errors.append(exc.message)):
        t = ch.topic
        if isinstance(d, TransformsMessage) and t in tf_topics:
            tf_left -= 1
            for tr in d.transforms:
                if not tr.child or not tr.parent:
                    continue
                prev = seen.edges.get(tr.child)
                if prev is not None and prev[0] != tr.parent:
                    seen.notes.append(f"frame {tr.child!r} has two parents in {t} ({prev[0]!r}, {tr.parent!r}); "
                                      "kept the first")
                    continue
                seen.edges[tr.child] = (tr.parent, tr.parent_T_child)
        elif isinstance(d, ImageMessage) and t not in seen.images:
            seen.images[t] = d
        elif isinstance(d, CameraInfoMessage) and t not in seen.infos:
            seen.infos[t] = d
        elif isinstance(d, CloudMessage) and t not in seen.clouds:
            seen.clouds[t] = d
        got_all = (len(seen.images) == len(image_topics) and len(seen.infos) == len(info_topics)
                   and len(seen.clouds) == len(cloud_topics))
        if got_all and tf_left <= 0 and inv.complete:
            break
    seen.notes.extend(errors[:5])
    return seen


def _pair_cameras(seen: _Seen, inv: Any) -> tuple[list[tuple[str, CameraInfoMessage]], list[str]]:
    """(image topic, camera info) pairs: by frame_id, else by topic namespace; one image topic per camera info."""
    counts = {t.name: t.count for t in inv.topics}
    notes: list[str] = []
    pairs: dict[str, str] = {}  # image topic -> info topic
    for it, img in sorted(seen.images.items()):
        match = [q for q, info in seen.infos.items() if img.frame_id and info.frame_id == img.frame_id]
        if not match:
            match = [q for q in seen.infos if it.startswith(_ns(q) + "/")]
            match.sort(key=lambda q: -len(_ns(q)))
            match = match[:1]
        if match:
            pairs[it] = sorted(match)[0] if len(match) > 1 else match[0]
        else:
            notes.append(f"image topic {it} has no camera info (frame {img.frame_id!r}): not added as a camera")
    by_info: dict[str, list[str]] = {}
    for it, q in pairs.items():
        by_info.setdefault(q, []).append(it)
    out = []
    for q, its in sorted(by_info.items()):
        its.sort(key=lambda t: (-counts.get(t, 0), t))
        if len(its) > 1:
            notes.append(f"camera info {q} matches image topics {its}; used {its[0]}")
        out.append((its[0], seen.infos[q]))
    return out, notes


def draft_rig_from_log(path: str | Path | McapLog, *, name: str | None = None,
                       limits: McapLimits | None = None) -> Rig:
    """A rig drafted from a log (see the module docstring). Raises :class:`InsufficientDataError` when the log has no
    usable sensor or a sensor frame is not connected to the static tf tree."""
    log = path if isinstance(path, McapLog) else open_log(path, limits)
    inv = log.inventory()
    seen = _collect(log)
    notes = list(seen.notes)
    pairs, pair_notes = _pair_cameras(seen, inv)
    notes.extend(pair_notes)

    cams: list[tuple[str, str, Intrinsics, str]] = []  # topic, frame, intrinsics, info topic
    for it, info in pairs:
        intr, why = intrinsics_from_camera_info(info)
        if intr is None:
            notes.append(f"{why}: camera {it} left out")
            continue
        frame = seen.images[it].frame_id or info.frame_id
        if (info.width, info.height) != (seen.images[it].width or info.width,
                                         seen.images[it].height or info.height):
            notes.append(f"{it}: images are {seen.images[it].width}x{seen.images[it].height}, camera info says "
                         f"{info.width}x{info.height}; used the camera info")
        cams.append((it, frame, intr, info.topic))
    lidars = [(t, c.frame_id) for t, c in sorted(seen.clouds.items())]
    counts = {t.name: t.count for t in inv.topics}
    sensors: list[tuple[str, str, str]] = []
    by_frame: dict[str, str] = {}
    candidates = [(t, f, "camera") for t, f, _, _ in cams] + [(t, f, "lidar") for t, f in lidars]
    for t, f, kind in sorted(candidates, key=lambda c: (c[2] != "camera", -counts.get(c[0], 0), c[0])):
        if f in by_frame:
            notes.append(f"{t} has the same frame_id {f!r} as {by_frame[f]}; left out")
            continue
        by_frame[f] = t
        sensors.append((t, f, kind))
    sensors.sort(key=lambda c: (c[2] != "camera", c[0]))
    if not sensors:
        raise InsufficientDataError(
            f"{log.path}: cannot draft a rig: no point-cloud topic and no image topic with camera info "
            f"(topics: {', '.join(f'{t.name} [{t.schema}]' for t in inv.topics) or 'none'})"
            + (f"; {'; '.join(notes)}" if notes else ""))
    for t, f, _ in sensors:
        if not f or not _FRAME_RE.match(f):
            raise InsufficientDataError(f"{log.path}: {t} has frame_id {f!r}, which cannot name a rig frame")
    if not seen.edges:
        raise InsufficientDataError(
            f"{log.path}: cannot place the sensors: the log has no static transforms (/tf_static); sensor frames: "
            + ", ".join(sorted({f for _, f, _ in sensors})))

    def chain(frame: str) -> list[str]:
        out = [frame]
        while out[-1] in seen.edges:
            nxt = seen.edges[out[-1]][0]
            if nxt in out:
                raise InsufficientDataError(f"{log.path}: /tf_static has a cycle: {' -> '.join([*out, nxt])}")
            out.append(nxt)
        return out

    chains = {}
    known = set(seen.edges) | {p for p, _ in seen.edges.values()}
    for t, f, _ in sensors:
        if f not in known:
            raise InsufficientDataError(
                f"{log.path}: sensor frame {f!r} (topic {t}) is not connected to the tf tree: no static transform "
                f"names it (frames in /tf_static: {', '.join(sorted(known))})")
        chains[t] = chain(f)
    roots = {c[-1] for c in chains.values()}
    if len(roots) > 1:
        by_root = {r: sorted(f for t, f, _ in sensors if chains[t][-1] == r) for r in sorted(roots)}
        raise InsufficientDataError(
            f"{log.path}: sensor frames are in disconnected tf trees: "
            + "; ".join(f"root {r!r}: {', '.join(fs)}" for r, fs in by_root.items()))
    root = roots.pop()
    sensor_frames = {f for _, f, _ in sensors}
    base = root
    extra: dict[str, tuple[str, np.ndarray]] = {}
    if root in sensor_frames:  # the tree is rooted at a sensor: put a base frame above it
        base = "base_link" if "base_link" not in known else f"{root}_base"
        extra[root] = (base, np.eye(4))
        notes.append(f"the tf tree is rooted at sensor frame {root!r}; added base frame {base!r} at its origin")
    edges = {**seen.edges, **extra}
    needed = [f for c in chains.values() for f in c[:-1]] + list(extra)
    intermediate = sorted({f for f in needed if f not in sensor_frames and f != base})
    dropped = sorted(set(seen.edges) - set(needed))
    if dropped:
        notes.append(f"tf frames not on a sensor's path left out: {', '.join(dropped)}")

    ids = _sensor_ids([t for t, _, _ in sensors])
    info_of = {t: q for t, _, _, q in cams}
    intr_of = {t: i for t, _, i, _ in cams}

    def ext(frame: str) -> dict[str, Any]:
        return Extrinsic.from_matrix(edges[frame][0], edges[frame][1], "prior").model_dump(mode="json")

    data = {
        "name": name or f"drafted from {log.path.name}"[:256],
        "base_frame": base,
        "sensors": [
            {"id": ids[t], "type": kind, "frame_id": f, "topic": t,
             **({"camera_info_topic": info_of[t], "intrinsics": intr_of[t].model_dump(mode="json")}
                if kind == "camera" else {}),
             "extrinsic": ext(f)}
            for t, f, kind in sensors
        ],
        "frames": [{"frame_id": f, "extrinsic": ext(f)} for f in intermediate],
        "metadata": {"drafted_from": str(log.path.name), "draft_notes": notes},
    }
    try:
        return Rig.parse(data)
    except RigValidationError as exc:
        raise InsufficientDataError(f"{log.path}: the drafted rig is invalid: {exc.message}") from None


__all__ = ["draft_rig_from_log", "intrinsics_from_camera_info"]
