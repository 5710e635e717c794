"""Frames of a simulated drive: :func:`simulate` (a lazy generator) and :func:`render_frame` (one snapshot)."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.errors import BadInputError
from calibbev.geometry import se3_inverse
from calibbev.rig import Rig
from calibbev.sim.camera import EgoBody, check_renderable, render_camera
from calibbev.sim.config import SimConfig
from calibbev.sim.lidar import Realism, beam_gains, cast_lidar, cast_lidar_rolling, sweep_fraction
from calibbev.sim.scene import Scene, StreetScene


def _sensor_rng(seed: int, index: int, k: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, 300, int(index), k])


def ego_body(cfg: SimConfig) -> EgoBody | None:
    """The ego vehicle's body that ``cfg.hood`` describes over the footprint of ``cfg.ego_box_m``, or None."""
    if cfg.hood is None:
        return None
    x0, y0, z0, x1, y1, _ = cfg.ego_box_m
    return EgoBody((x0, y0, z0, x1, y1), cfg.hood.height_m, cfg.hood.crown_m, cfg.hood.color, cfg.hood.highlight)


def hood_cameras(rig: Rig, cfg: SimConfig, body: EgoBody | None) -> set[str]:
    """The ids of the cameras that render the ego body: ``cfg.hood.cameras`` (each must be a camera of the rig), or
    every camera whose centre the body does not contain. A named camera inside the body is an error (it would see
    nothing but the body's inside)."""
    if body is None or cfg.hood is None:
        return set()
    ids = {c.id for c in rig.cameras}
    if cfg.hood.cameras is None:
        return {c.id for c in rig.cameras if not body.contains(rig.base_T(c.id)[:3, 3])}
    unknown = sorted(set(cfg.hood.cameras) - ids)
    if unknown:
        raise BadInputError(f"SimConfig.hood.cameras names {unknown}, which are not cameras of rig {rig.name!r} "
                            f"(its cameras: {sorted(ids)})")
    inside = [c for c in cfg.hood.cameras if body.contains(rig.base_T(c)[:3, 3])]
    if inside:
        raise BadInputError(f"SimConfig.hood.cameras: {inside} are inside the ego body (top {cfg.hood.height_m} m + "
                            f"crown {cfg.hood.crown_m} m over the footprint of ego_box_m); lower hood.height_m or "
                            f"leave them out")
    return set(cfg.hood.cameras)


def with_hood_masks(rig: Rig, cfg: SimConfig, margin_px: int = 2) -> Rig:
    """``rig`` with each camera that sees ``cfg.hood`` given an ``image_mask``: the outline of the pixels whose rays
    enter the ego body, grown by ``margin_px`` (what a fleet engineer draws for a real hood: a little more than the
    body). Cameras that see none of it, and a rig without a hood, are returned as they are."""
    import cv2

    from calibbev.sim.camera import intersect_ego_body, pixel_rays

    body = ego_body(cfg)
    d = rig.to_dict()
    for cid in sorted(hood_cameras(rig, cfg, body)):
        assert body is not None
        intr = rig.sensor(cid).intrinsics
        assert intr is not None
        t, _ = intersect_ego_body(body, rig.base_T(cid), pixel_rays(intr).reshape(3, -1))
        hit = np.isfinite(t).reshape(intr.height, intr.width).astype(np.uint8)
        if not hit.any():
            continue
        if margin_px > 0:
            hit = cv2.dilate(hit, np.ones((2 * margin_px + 1, 2 * margin_px + 1), np.uint8))
        contours, _ = cv2.findContours(hit, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        # findContours follows the outer pixel centres: push each vertex half a pixel out, clipped to the image
        polys = []
        for c in contours:
            if len(c) < 3:
                continue
            xy = c[:, 0, :].astype(np.float64)
            centre = xy.mean(axis=0)
            xy += 0.5 * np.sign(xy - centre)
            xy[:, 0] = np.clip(xy[:, 0], -0.5, intr.width - 0.5)
            xy[:, 1] = np.clip(xy[:, 1], -0.5, intr.height - 0.5)
            polys.append(xy.tolist())
        if polys:
            next(sd for sd in d["sensors"] if sd["id"] == cid)["image_mask"] = polys
    return Rig.parse(d)


def render_frame(
    scene: Scene, rig: Rig, world_T_rig: np.ndarray, *, time_s: float = 0.0, config: SimConfig | None = None,
    index: int = 0, stamp_ns: int | None = None, camera_world_T_rig: np.ndarray | None = None,
    camera_time_s: float | None = None, camera_stamp_ns: int | None = None,
    camera_at: dict[str, tuple[np.ndarray, float, int]] | None = None,
    world_T_rig_at: Callable[[float], np.ndarray] | None = None,
    lidar_at: dict[str, tuple[np.ndarray, float, int]] | None = None,
) -> Frame:
    """Render every camera and LiDAR of ``rig`` at pose ``world_T_rig`` (4x4) in ``scene``.

    The measurement noise is drawn from generators seeded by ``(scene.seed, index, sensor)``, so the same call
    gives bit-identical output. Cameras may be captured at another instant than the LiDARs: pass
    ``camera_world_T_rig`` / ``camera_time_s`` / ``camera_stamp_ns`` (default: the LiDAR's), or per camera
    ``camera_at = {camera id: (world_T_rig, time_s, stamp_ns)}``; likewise a LiDAR that sweeps at another instant,
    ``lidar_at = {lidar id: (world_T_rig, time_s, stamp_ns)}``.

    With ``config.rolling_sweep`` each LiDAR's sweep is measured over the frame period before the stamp
    (:func:`calibbev.sim.lidar.cast_lidar_rolling`) from the rig's pose at each instant, ``world_T_rig_at(t)`` (t in
    scene seconds, like ``time_s``; None: the rig stands still at ``world_T_rig``), and the sweeps carry per-point
    times (``LidarSweep.time_ns``). A camera with a ``rolling_shutter`` in the rig reads its lines out around its
    stamp from the rig's pose at each line's instant (:func:`calibbev.sim.camera.render_camera`; ``world_T_rig_at``
    is needed for it, else the rig stands still over the readout).

    Returns:
        A :class:`Frame` with ``gt_rig = rig`` and ``meta`` holding ``scene_seed``, ``world_T_rig`` (4x4 nested list),
        ``time_s``, per-camera ``exposure``, with a rolling sweep ``sweep_start`` (``stamp_ns`` and ``world_T_rig``
        where the sweeps began: the writer's odometry covers the whole sweep) and, with ``config.keep_depth``,
        ``depth`` (camera id -> H x W float32).
    """
    cfg = config or SimConfig()
    world_T_rig = np.asarray(world_T_rig, dtype=np.float64)
    if world_T_rig.shape != (4, 4):
        raise BadInputError(f"world_T_rig must be 4x4, got {world_T_rig.shape}")
    if stamp_ns is None:
        stamp_ns = cfg.start_time_ns + round(time_s * 1e9)
    cam_pose = world_T_rig if camera_world_T_rig is None else np.asarray(camera_world_T_rig, dtype=np.float64)
    cam_time = time_s if camera_time_s is None else camera_time_s
    cam_stamp = stamp_ns if camera_stamp_ns is None else camera_stamp_ns
    images: dict[str, CameraImage] = {}
    depth: dict[str, np.ndarray] = {}
    exposure: dict[str, float] = {}
    body = ego_body(cfg)
    with_body = hood_cameras(rig, cfg, body)
    for k, cam in enumerate(rig.cameras):
        assert cam.intrinsics is not None
        rng = _sensor_rng(scene.seed, index, k)
        gain = float(math.exp(rng.normal(0.0, cfg.exposure_jitter))) if cfg.exposure_jitter > 0 else 1.0
        wb = tuple(np.clip(1.0 + rng.normal(0.0, cfg.white_balance_jitter, 3), 0.8, 1.25)) \
            if cfg.white_balance_jitter > 0 else (1.0, 1.0, 1.0)
        pose_c, time_c, stamp_c = (camera_at or {}).get(cam.id, (cam_pose, cam_time, cam_stamp))
        hood = {"ego_body": body, "rig_T_cam": rig.base_T(cam.id)} if cam.id in with_body else {}
        lines = {}
        if cam.rolling_shutter is not None and world_T_rig_at is not None:
            lines = {"shutter": cam.rolling_shutter,
                     "world_T_cam_at": _line_pose(world_T_rig_at, np.asarray(pose_c, np.float64), time_c,
                                                  rig.base_T(cam.id))}
        out = render_camera(scene, cam.intrinsics, np.asarray(pose_c, np.float64) @ rig.base_T(cam.id), time_s=time_c,
                            far_m=cfg.camera_far_m, rng=rng, noise_std=cfg.image_noise_std, exposure=gain,
                            white_balance=wb, cam_id=cam.id, vignetting=cfg.vignetting,  # type: ignore[arg-type]
                            blur_sigma_px=cfg.blur_sigma_px, motion_blur_px=cfg.motion_blur_px, **hood, **lines)
        images[cam.id] = CameraImage(out.image, int(stamp_c))
        exposure[cam.id] = gain
        if cfg.keep_depth:
            depth[cam.id] = out.depth
    clouds: dict[str, LidarSweep] = {}
    rig_T_world = se3_inverse(world_T_rig)
    period_ns = round(1e9 / cfg.frame_rate_hz)
    pose_at = world_T_rig_at if world_T_rig_at is not None else (lambda _t: world_T_rig)
    for j, lid in enumerate(rig.lidars):
        rng = _sensor_rng(scene.seed, index, 1000 + j)
        pattern = cfg.pattern_for(lid.id)
        realism = Realism(glass_dropout=cfg.glass_dropout, range_dropout=cfg.range_dropout,
                          grazing_dropout=cfg.grazing_dropout,
                          beam_gain=beam_gains(lid.id, pattern.n_beams, cfg.beam_gain_jitter, cfg.beam_gain_seed))
        noise = {"rng": rng, "range_noise_m": cfg.range_noise_m, "dropout": cfg.dropout,
                 "intensity_scale": cfg.intensity_scale, "intensity_falloff_m": cfg.intensity_falloff_m,
                 "ego_box_m": cfg.ego_box_m, "realism": realism}
        pose_l, time_l, stamp_l = (lidar_at or {}).get(lid.id, (world_T_rig, time_s, stamp_ns))
        pose_l = np.asarray(pose_l, np.float64)
        if cfg.rolling_sweep:
            cast = cast_lidar_rolling(scene, pose_at, rig.base_T(lid.id), pattern, stamp_s=time_l,
                                      period_ns=period_ns, residual_m=cfg.rolling_residual_m, **noise)
        else:
            cast = cast_lidar(scene, pose_l @ rig.base_T(lid.id), pattern, time_s=time_l,
                              rig_T_world=se3_inverse(pose_l) if lid.id in (lidar_at or {}) else rig_T_world, **noise)
        clouds[lid.id] = LidarSweep(cast.points, int(stamp_l), time_ns=cast.time_ns)
    meta: dict[str, Any] = {
        "source": "calibbev.sim", "scene_seed": int(scene.seed), "time_s": float(time_s),
        "world_T_rig": world_T_rig.tolist(), "exposure": exposure,
    }
    if cfg.rolling_sweep and rig.lidars:
        start = np.asarray(pose_at(time_s - period_ns * 1e-9), np.float64)
        meta["sweep_start"] = {"stamp_ns": int(stamp_ns) - period_ns, "world_T_rig": start.tolist()}
    if lidar_at:
        meta["lidar_world_T_rig"] = {lid: np.asarray(p[0], np.float64).tolist() for lid, p in lidar_at.items()}
    if camera_at:
        meta["camera_world_T_rig"] = {c: np.asarray(p[0], np.float64).tolist() for c, p in camera_at.items()}
    elif camera_world_T_rig is not None:
        meta["camera_world_T_rig"] = cam_pose.tolist()
    if cfg.keep_depth:
        meta["depth"] = depth
    return Frame(timestamp_ns=int(stamp_ns), images=images, clouds=clouds, gt_rig=rig, index=index, meta=meta)


def _line_pose(world_T_rig_at: Callable[[float], np.ndarray], world_T_rig: np.ndarray, time_s: float,
               rig_T_cam: np.ndarray) -> Callable[[float], np.ndarray]:
    """The camera's world pose ``δ`` seconds after its stamp (a rolling shutter's line): the rig's pose at the stamp
    ``world_T_rig`` moved by the trajectory's motion from ``time_s`` to ``time_s + δ``."""
    at_stamp_inv = se3_inverse(np.asarray(world_T_rig_at(time_s), np.float64))

    def at(dt: float) -> np.ndarray:
        return world_T_rig @ at_stamp_inv @ np.asarray(world_T_rig_at(time_s + dt), np.float64) @ rig_T_cam
    return at


def trigger_offsets_ns(rig: Rig, cfg: SimConfig) -> dict[str, int]:
    """Each camera's stamp minus the sweep's with ``camera_trigger='azimuth'``: the sweep lasts one frame period and
    ends at the stamp; the beam starts behind the rig (azimuth 180°) and turns counter-clockwise, and a camera fires
    when it passes the azimuth of its optical axis (plus ``camera_offset_ns``). A rolling sweep
    (``SimConfig.rolling_sweep``) casts its columns at the same instants (:func:`calibbev.sim.lidar.column_times_ns`),
    so a camera sees the world as the beam sweeping past it does."""
    period_ns = round(1e9 / cfg.frame_rate_hz)
    out = {}
    for cam in rig.cameras:
        axis = rig.base_T(cam.id)[:3, 2]  # optical axis in the rig frame
        frac = float(sweep_fraction(math.atan2(axis[1], axis[0])))  # share of the sweep done when the beam is there
        out[cam.id] = round(-period_ns + frac * period_ns) + cfg.camera_offset_ns
    return out


def check_rig(rig: Rig) -> None:
    """Raise if the simulator cannot render this rig (no sensors, distorted cameras)."""
    if not isinstance(rig, Rig):
        raise BadInputError(f"rig must be a calibbev.rig.Rig, got {type(rig).__name__}")
    if not rig.cameras and not rig.lidars:
        raise BadInputError(f"rig {rig.name!r} has no cameras and no LiDARs to simulate")
    for cam in rig.cameras:
        assert cam.intrinsics is not None
        check_renderable(cam.intrinsics, cam.id)


def simulate(rig: Rig, n_frames: int, seed: int, config: SimConfig | None = None) -> Iterator[Frame]:
    """A drive of ``n_frames`` frames along the street of scene ``seed``, rendered lazily one frame at a time.

    Frame ``i`` is at ``t = i / frame_rate_hz`` seconds with stamp ``start_time_ns + round(t * 1e9)``; cameras are
    stamped (and rendered) ``camera_offset_ns`` later. The output depends only on (rig, seed, config): re-running
    gives bit-identical frames, and the first k frames of a longer run equal a shorter run's.
    """
    cfg = config or SimConfig()
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 0:
        raise BadInputError(f"n_frames must be an int >= 0, got {n_frames!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise BadInputError(f"seed must be an int >= 0, got {seed!r}")
    check_rig(rig)
    hood_cameras(rig, cfg, ego_body(cfg))  # raises now, not at the first frame, for a bad hood.cameras
    scene = StreetScene(int(seed), cfg.scene, cfg.speed_mps)
    return _drive(scene, rig, int(n_frames), cfg)


def _drive(scene: StreetScene, rig: Rig, n_frames: int, cfg: SimConfig) -> Iterator[Frame]:
    traj = scene.trajectory
    for i in range(n_frames):
        t = i / cfg.frame_rate_hz
        stamp = cfg.start_time_ns + round(i * 1e9 / cfg.frame_rate_hz)
        kw: dict[str, Any] = {}
        if cfg.camera_trigger == "azimuth":
            offs = trigger_offsets_ns(rig, cfg)
            kw = {"camera_at": {c: (traj.pose(t + o * 1e-9), t + o * 1e-9, stamp + o) for c, o in offs.items()}}
        elif cfg.camera_offset_ns:
            tc = t + cfg.camera_offset_ns * 1e-9
            kw = {"camera_world_T_rig": traj.pose(tc), "camera_time_s": tc,
                  "camera_stamp_ns": stamp + cfg.camera_offset_ns}
        if cfg.rolling_sweep or rig.rolling_shutters:
            kw["world_T_rig_at"] = traj.pose
        offs_l = {lid.id: cfg.lidar_offset_ns[lid.id] for lid in rig.lidars if cfg.lidar_offset_ns.get(lid.id)}
        if offs_l:
            kw["lidar_at"] = {lid: (traj.pose(t + o * 1e-9), t + o * 1e-9, stamp + o) for lid, o in offs_l.items()}
        yield render_frame(scene, rig, traj.pose(t), time_s=t, config=cfg, index=i, stamp_ns=stamp, **kw)
