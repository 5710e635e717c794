"""Decision by evidence on the simulator: verdicts, errors and stated bounds for the true rig and perturbed priors.

    python bench/decision.py [--logs 20] [--frames 12] [--seed 500] [--out decision.json] [--perturb 0,1,2,5]
        [--motion none|uncompensated|odometry|registration] [--rolling] [--deskew on|off|both]
        [--rig rigs/synthetic_dual_lidar.json --lidar lidar_front --lidar-offset-ms 30] [--hood unmasked|masked]
        [--image-format jpeg|h264] [--source mcap|folder]
        [--shutter-ms 30 --shutter-stamp-at 0.5 --shutter-model on|off|both] [--trigger azimuth|stamp]
        [--camera-latency-ms 20] [--late-camera cam_front_left:30] [--turn-camera cam_back_left:2] [--frame-rate-hz 0.5]
        [--camera-stamps checked|trusted]

Each log is a fresh simulated drive of ``rigs/synthetic_surround6.json`` (scene seeds from ``--seed`` on, not the
ones used in development). Every log is calibrated from its true rig (perturbation 0) and from priors moved by
k° / k·0.05 m (rotation and translation in random directions, seeded), with the default ``CalibrationOptions``.
Reported per perturbation: verdict counts; wrong moves (a ``calibrated`` result farther from the truth than the
prior, or, from the true rig, farther than 0.4° / 0.05 m); errors of the prior and of the result; and how often the
stated bound covers the true error (docs/RESULTS.md, "Decision by evidence").

With ``--motion`` the cameras fire as the LiDAR's beam passes them (``SimConfig(camera_trigger="azimuth")``: up to
one sweep period before the sweep's stamp, while the rig drives at 5-12 m/s), and each log is written to MCAP (JPEG)
and calibrated from it with the default sync: ``uncompensated`` without odometry and ``ego_motion="off"``,
``registration`` without odometry (the engine registers each edge frame's sweep to the one before), ``odometry``
with ``/tf`` from the simulator's poses; the engine moves each camera's view to the sweep's instant.
``--image-format h264`` writes the cameras as ``CompressedVideo`` streams instead (a keyframe every 10 images).
``--source folder`` writes a frame folder instead (``write_frame_folder``: PNG images, no poses, as the frames API
takes them), so with ``--motion registration`` the engine links consecutive frames itself.

With ``--rolling`` (needs ``--motion``) the LiDAR's sweep rolls too (``SimConfig(rolling_sweep=True)``): each column is
measured from the rig's pose when the beam passes it, over the 100 ms before the stamp, and reported in the LiDAR
frame at its own instant with its time (written as the cloud's ``t`` field). ``--deskew`` says whether the engine
moves each sweep's points to its stamp first (``CalibrationOptions.deskew``); ``both`` calibrates every log and prior
both ways (the same simulated log), and the table has a row per setting.

``--lidar`` picks the LiDAR that is perturbed and calibrated (default: the rig's first), and ``--lidar-offset-ms``
sweeps every LiDAR but the first that much after it (``SimConfig.lidar_offset_ns``: LiDARs that are not
phase-locked), so a second LiDAR's motion is measured from its own sweep.

``--shutter-ms R`` (needs ``--motion``) gives every camera a rolling shutter reading its lines out top to bottom over
``R`` ms around its stamp (``RollingShutter(readout_s=R / 1000, stamp_at=--shutter-stamp-at)``; 0.5: the stamp at the
middle line, 0: at the first line, as many drivers stamp a frame when its readout starts): the simulator renders
each band of lines from the rig's pose at its instant. ``--shutter-model`` says whether the rig the engine is given
(the truth and every prior) declares it (``on``), or takes every camera as a global shutter (``off``, what the engine
did before rolling shutters were modelled); ``both`` calibrates every log and prior both ways. ``--trigger stamp``
fires every camera at the sweep's stamp instead of as the beam passes it (``SimConfig(camera_trigger="stamp")``, a
rig triggered with its LiDAR): the cameras then need no motion of their own, but a rolling shutter's lines still do.

``--camera-latency-ms L`` (needs ``--motion``) stamps every image ``L`` ms after it was captured, as a driver that
stamps a frame when it arrives does; the odometry stays true (its poses at the stamped instants are where the rig
was then). The engine is not told: this measures what an unknown camera delay does. ``--late-camera CAM:MS`` (may be
repeated) stamps only camera ``CAM``'s images ``MS`` ms late, on top of ``--camera-latency-ms``: cameras whose
delays differ, as a rig mixing camera models or drivers has. ``--turn-camera CAM:DEG`` gives the engine a rig (the
truth and every prior) whose camera ``CAM`` is turned ``DEG``° about its image's vertical axis: a camera whose
extrinsic is wrong, for telling that apart from one whose stamps are. ``--frame-rate-hz F`` spaces
the frames ``1 / F`` s apart (``SimConfig.frame_rate_hz``, default 10): at 0.5 Hz, 8 frames span 16 s of a drive
whose speed swings by up to a quarter of its mean, so frames differ in speed (what tells a camera delay from a
translation along the drive). ``--camera-stamps trusted`` calibrates with ``CalibrationOptions(camera_stamps=
"trusted")``: no camera-delay profile and no timing check (what the engine did before them). ``--late-cameras
left_out`` leaves a camera whose stamps alone are off out of the decision (``CalibrationOptions.late_cameras``;
the default brings it back at its own delay).

``--hood unmasked`` renders the ego vehicle's hood and boot into every camera that sees them (``SimConfig.hood``);
``--hood masked`` also gives the rig (the truth and every prior) each camera's ``image_mask`` of them, as a fleet
engineer would draw it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def perturb(rig, lidar: str, deg: float, rng: np.random.Generator):
    """The rig with the LiDAR moved by ``deg``° and ``deg * 0.05`` m in random directions (``deg`` 0: the rig)."""
    from calibbev.data.perturb import offset_pose

    if deg == 0:
        return rig
    return rig.with_sensor_pose(lidar, rig.base_T(lidar) @ offset_pose(deg, deg * 0.05, rng), "prior")


def err(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    from calibbev.aggregate import residuals

    r, t = residuals(a[None], b)
    return float(r[0]), float(t[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=20)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--seed", type=int, default=500)
    ap.add_argument("--perturb", default="0,1,2,5", help="prior perturbations in degrees (k° and k*0.05 m)")
    ap.add_argument("--rig", default=str(REPO / "rigs" / "synthetic_surround6.json"))
    ap.add_argument("--out")
    ap.add_argument("--motion", choices=("none", "uncompensated", "registration", "odometry"), default="none",
                    help="cameras fire as the beam passes them (up to a sweep before its stamp) while the rig moves; "
                         "the log is written to MCAP and calibrated from it: with ego_motion off, from registering "
                         "sweeps (no odometry), or with /tf odometry")
    ap.add_argument("--rolling", action="store_true",
                    help="rolling sweep: each column measured at its own instant while the rig moves (with --motion)")
    ap.add_argument("--deskew", choices=("on", "off", "both"), default="on",
                    help="CalibrationOptions.deskew (both: each log and prior calibrated with and without)")
    ap.add_argument("--lidar", help="the LiDAR to perturb and calibrate (default: the rig's first)")
    ap.add_argument("--hood", choices=("none", "unmasked", "masked"), default="none",
                    help="the ego hood in the images (SimConfig.hood); masked: the rig also carries each camera's "
                         "image_mask of it (calibbev.sim.simulate.with_hood_masks)")
    ap.add_argument("--lidar-offset-ms", type=float, default=0.0,
                    help="every LiDAR but the first sweeps this much after it (with --motion)")
    ap.add_argument("--image-format", choices=("jpeg", "h264"), default="jpeg",
                    help="how the MCAP log stores the images (with --motion)")
    ap.add_argument("--source", choices=("mcap", "folder"), default="mcap",
                    help="with --motion: an MCAP log, or a frame folder without poses (--motion registration only)")
    ap.add_argument("--shutter-ms", type=float, default=0.0,
                    help="every camera has a rolling shutter with this readout (ms, top to bottom; with --motion)")
    ap.add_argument("--shutter-stamp-at", type=float, default=0.5,
                    help="with --shutter-ms: where in the readout the stamp falls (0 first line, 1 last line)")
    ap.add_argument("--trigger", choices=("azimuth", "stamp"), default="azimuth",
                    help="with --motion: cameras fire as the beam passes them, or all at the sweep's stamp")
    ap.add_argument("--camera-latency-ms", type=float, default=0.0,
                    help="with --motion: every image is stamped this long after its capture (an unknown delay)")
    ap.add_argument("--late-camera", action="append", default=[], metavar="CAM:MS",
                    help="with --motion: this camera's images are stamped MS ms later still (repeatable)")
    ap.add_argument("--turn-camera", metavar="CAM:DEG",
                    help="the engine's rig has this camera turned DEG degrees about its image's vertical axis")
    ap.add_argument("--frame-rate-hz", type=float, default=10.0,
                    help="with --motion: frames per second of the drive (0.5: 8 frames over 16 s of changing speed)")
    ap.add_argument("--camera-stamps", choices=("auto", "checked", "trusted"), default="auto",
                    help="CalibrationOptions.camera_stamps: test the stamps against the log (default), or trust them")
    ap.add_argument("--late-cameras", choices=("corrected", "left_out"), default="corrected",
                    help="CalibrationOptions.late_cameras: a camera whose stamps alone are off is brought back at its "
                         "own delay (default) or left out")
    ap.add_argument("--shutter-model", choices=("on", "off", "both"), default="on",
                    help="with --shutter-ms: the engine's rig declares the rolling shutter (on), not (off), or both")
    ap.add_argument("--table", metavar="JSON", help="print the tables of a saved --out file and exit (runs nothing)")
    args = ap.parse_args()
    if args.table:
        saved = json.loads(Path(args.table).read_text())
        print(table(saved, sorted({r["perturb_deg"] for r in saved})))
        print()
        print(camera_table(saved, sorted({r["perturb_deg"] for r in saved})))
        return
    if args.shutter_ms and args.motion == "none":
        ap.error("--shutter-ms needs --motion (a rolling shutter only shows while the rig moves)")
    if args.source == "folder" and (args.motion not in ("registration", "uncompensated") or args.rolling):
        ap.error("--source folder has no odometry and no per-point times: use --motion registration or "
                 "uncompensated, without --rolling")
    if args.rolling and args.motion == "none":
        ap.error("--rolling needs --motion (the rolling sweep is read back from an MCAP log)")

    import tempfile

    from calibbev.data.ego_motion import CAMERA_POSE_KEY, LIDAR_POSE_KEY, POSE_KEY
    from calibbev.data.files import write_frame_folder
    from calibbev.data.mcap_write import write_log
    from calibbev.engine import CalibrationOptions, FolderSource, McapSource, calibrate, load_model
    from calibbev.rig import Rig
    from calibbev.sim.config import HoodConfig, SimConfig
    from calibbev.sim.simulate import simulate, with_hood_masks

    truth = Rig.load(args.rig)
    hood = HoodConfig() if args.hood != "none" else None
    if args.hood == "masked":
        truth = with_hood_masks(truth, SimConfig(hood=hood))
    global_truth = truth  # the rig as the engine is given it with --shutter-model off
    if args.shutter_ms:
        truth = with_rolling_shutter(truth, args.shutter_ms * 1e-3, args.shutter_stamp_at)
    shutter_models = {"on": [True], "off": [False], "both": [True, False]}[args.shutter_model] \
        if args.shutter_ms else [True]
    lid = args.lidar or truth.lidars[0].id
    late = late_cameras(ap, args.late_camera, truth)
    given = truth  # the rig the engine is given (priors are perturbed from it)
    if args.turn_camera:
        (cam, deg), = late_cameras(ap, [args.turn_camera], truth).items()
        given = turned_camera(truth, cam, deg)
    if (late or args.camera_latency_ms) and args.motion == "none":
        ap.error("--camera-latency-ms and --late-camera need --motion (a delay only shows while the rig moves)")
    if lid not in {s.id for s in truth.lidars}:
        ap.error(f"--lidar {lid!r}: the rig's LiDARs are {', '.join(s.id for s in truth.lidars)}")
    offsets = {s.id: round(args.lidar_offset_ms * 1e6) for s in truth.lidars[1:]} if args.lidar_offset_ms else {}
    model = load_model()
    opts = CalibrationOptions(max_frames=args.frames, overlays=False, per_camera_frames=4,
                              ego_motion="off" if args.motion == "uncompensated" else "auto", lidar_ids=[lid],
                              camera_stamps=args.camera_stamps, late_cameras=args.late_cameras)
    levels = [float(x) for x in args.perturb.split(",")]
    deskews = {"on": [True], "off": [False], "both": [True, False]}[args.deskew]
    if len(deskews) > 1 and len(shutter_models) > 1:
        ap.error("--deskew both and --shutter-model both: one at a time")
    runs = []
    tmp = tempfile.TemporaryDirectory(prefix="calibbev-decision-")
    for i in range(args.logs):
        seed = args.seed + i
        t0 = time.perf_counter()
        cfg = SimConfig(camera_trigger=args.trigger, rolling_sweep=args.rolling, lidar_offset_ns=offsets, hood=hood,
                        frame_rate_hz=args.frame_rate_hz) \
            if args.motion != "none" else SimConfig(hood=hood)
        frames = list(simulate(truth, args.frames, seed=seed, config=cfg))
        if args.camera_latency_ms or late:
            delay_images(frames, {c.id: round((args.camera_latency_ms + late.get(c.id, 0.0)) * 1e6)
                                  for c in truth.cameras}, seed, cfg)
        source = frames
        if args.motion != "none" and args.source == "folder":
            for f in frames:  # a folder carries no poses
                for key in (POSE_KEY, CAMERA_POSE_KEY, LIDAR_POSE_KEY):
                    f.meta.pop(key, None)
            source = FolderSource(path=write_frame_folder(Path(tmp.name) / f"drive{seed}", frames))
        elif args.motion != "none":
            source = McapSource(path=write_log(Path(tmp.name) / f"drive{seed}.mcap", truth, frames,
                                               image_format=args.image_format,
                                               odometry_frame="odom" if args.motion == "odometry" else None))
        t_sim = time.perf_counter() - t0
        for deg, deskew, modelled in ((d, k, m) for d in levels for k in deskews for m in shutter_models):
            prior = perturb(given if modelled else global_truth, lid, deg, np.random.default_rng([seed, int(deg * 10)]))
            t0 = time.perf_counter()
            res = calibrate(prior, source, opts.replace(deskew=deskew), model=model).lidars[0]
            gt = truth.base_T(lid)
            e_res = err(np.array(res.rig_T_lidar), gt)
            e_prior = err(prior.base_T(lid), gt)
            e_net = err(np.array(res.network_rig_T_lidar), gt)
            u = res.uncertainty
            motion_line = next((w for w in res.warnings if w.startswith("ego-motion")), None)
            run = {"seed": seed, "lidar": lid, "perturb_deg": deg, "rolling": args.rolling, "deskew": deskew,
                   "trigger": args.trigger if args.motion != "none" else None,
                   "camera_latency_ms": args.camera_latency_ms, "late_cameras_ms": late or None,
                   "turned_camera": args.turn_camera,
                   "frame_rate_hz": args.frame_rate_hz if args.motion != "none" else None,
                   "camera_stamps": args.camera_stamps, "late_cameras": args.late_cameras,
                   "shutter_ms": args.shutter_ms, "shutter_stamp_at": args.shutter_stamp_at,
                   "shutter_modelled": modelled if args.shutter_ms else None,
                   "image_format": args.image_format if args.motion != "none" else None,
                   "source": args.source if args.motion != "none" else "memory",
                   "ego_motion": motion_line, "verdict": res.verdict, "drift": res.drift,
                   "error_rot_deg": e_res[0], "error_trans_m": e_res[1], "prior_rot_deg": e_prior[0],
                   "prior_trans_m": e_prior[1], "network_rot_deg": e_net[0], "network_trans_m": e_net[1],
                   "bound_rot_deg": u.bound_rot_deg, "bound_trans_m": u.bound_trans_m,
                   "p_value": res.evidence.p_value if res.evidence else None,
                   "gain": (res.evidence.prior_cost - res.evidence.result_cost) / res.evidence.prior_cost
                   if res.evidence else None,
                   "reason": res.verdict_reason, "seconds": time.perf_counter() - t0, "sim_seconds": t_sim,
                   "suspects": [c.camera_id for c in res.cameras if c.status == "suspect"],
                   "camera_status": {c.camera_id: c.status for c in res.cameras if c.status != "ok"},
                   **timing_fields(res)}
            runs.append(run)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in run.items()
                              if k != "reason"}), file=sys.stderr, flush=True)
    tmp.cleanup()
    print(table(runs, levels, by="deskew" if len(deskews) > 1 else "shutter_modelled" if len(shutter_models) > 1
                else None))
    if late or args.turn_camera:
        print()
        print(camera_table(runs, levels))
    if args.out:
        Path(args.out).write_text(json.dumps(runs, indent=1) + "\n")


def timing_fields(res) -> dict:
    """The camera-delay profile of a result (``edge_alignment.timing``), flat: basis, delay and plausible range (ms);
    and each camera's own delay (ms, ``cameras[].timing``) with the cameras whose stamps are off against the others'."""
    cams = {"camera_delays_ms": {c.camera_id: round(1e3 * c.timing.delay_s, 1) for c in res.cameras
                                 if c.timing is not None},
            "cameras_off": [c.camera_id for c in res.cameras if c.timing is not None and c.timing.off]}
    t = res.edge_alignment.timing if res.edge_alignment is not None else None
    if t is None:
        return {"timing_basis": None, "timing_delay_ms": None, "timing_plausible_ms": None, **cams}
    return {"timing_basis": t.basis, "timing_delay_ms": round(1e3 * t.delay_s, 1),
            "timing_plausible_ms": [round(1e3 * x) for x in t.plausible_s], **cams}


def wrong(r: dict) -> bool:
    """A confidently wrong result: ``calibrated`` farther from the truth than the prior (from the true rig: farther
    than 0.4° / 0.05 m), or ``confirmed`` for a prior more than 0.4° / 0.05 m off."""
    if r["verdict"] == "confirmed":
        return r["prior_rot_deg"] > 0.4 or r["prior_trans_m"] > 0.05
    if r["verdict"] != "calibrated":
        return False
    if r["perturb_deg"] == 0:
        return r["error_rot_deg"] > 0.4 or r["error_trans_m"] > 0.05
    return r["error_rot_deg"] > r["prior_rot_deg"] + 1e-9 or r["error_trans_m"] > r["prior_trans_m"] + 1e-9


def covered(r: dict) -> bool | None:
    """Whether the stated bound holds the true error (a rotation-only result states no translation bound)."""
    if r["bound_rot_deg"] is None:
        return None
    return r["error_rot_deg"] <= r["bound_rot_deg"] and (r["bound_trans_m"] is None
                                                         or r["error_trans_m"] <= r["bound_trans_m"])


def turned_camera(rig, cam: str, deg: float):
    """``rig`` with camera ``cam`` turned ``deg``° about its optical frame's y axis (the image's vertical)."""
    from calibbev.geometry import axis_angle_to_matrix

    T = rig.base_T(cam).copy()
    T[:3, :3] = T[:3, :3] @ axis_angle_to_matrix(np.radians([0.0, deg, 0.0]))
    return rig.with_sensor_pose(cam, T, "prior")


def late_cameras(ap, specs: list[str], rig) -> dict[str, float]:
    """``CAM:X`` values (``--late-camera CAM:MS``, ``--turn-camera CAM:DEG``) as ``{camera: X}`` (an unknown camera
    or a bad number is a usage error)."""
    out: dict[str, float] = {}
    names = [c.id for c in rig.cameras]
    for spec in specs:
        cam, sep, ms = spec.rpartition(":")
        if not sep or cam not in names:
            ap.error(f"{spec!r}: expected CAM:NUMBER with CAM one of {', '.join(names)}")
        try:
            out[cam] = out.get(cam, 0.0) + float(ms)
        except ValueError:
            ap.error(f"{spec!r}: {ms!r} is not a number")
    return out


def delay_images(frames, delay_ns: int | dict[str, int], seed: int, cfg) -> None:
    """Stamp every image ``delay_ns`` after its capture (a dict: each camera's own delay, 0 for those it does not
    name), with the rig's true pose at the stamped instant (what the odometry says then), in place."""
    from calibbev.data.ego_motion import CAMERA_POSE_KEY
    from calibbev.data.frame import CameraImage
    from calibbev.sim.scene import StreetScene

    traj = StreetScene(seed, cfg.scene, cfg.speed_mps).trajectory
    for f in frames:
        poses = {}
        for c, im in list(f.images.items()):
            stamp = im.stamp_ns + (delay_ns.get(c, 0) if isinstance(delay_ns, dict) else delay_ns)
            f.images[c] = CameraImage(im.image, stamp)
            poses[c] = np.asarray(traj.pose((stamp - cfg.start_time_ns) * 1e-9), np.float64).tolist()
        f.meta[CAMERA_POSE_KEY] = poses


def with_rolling_shutter(rig, readout_s: float, stamp_at: float = 0.5):
    """``rig`` with every camera a rolling shutter of ``readout_s`` (top to bottom, stamped at ``stamp_at``)."""
    from calibbev.rig import Rig

    d = rig.model_dump()
    for s in d["sensors"]:
        if s["type"] == "camera":
            s["rolling_shutter"] = {"readout_s": readout_s, "stamp_at": stamp_at}
    return Rig.model_validate(d)


def table(runs: list[dict], levels: list[float], by: str | None = None) -> str:
    """The markdown table; ``by``: a boolean run key (``deskew``, ``shutter_modelled``) that splits each row."""
    head = {"deskew": "deskew | ", "shutter_modelled": "shutter modelled | "}.get(by or "", "")
    rows = ["| " + head + "prior | logs | calibrated | confirmed | inconclusive | wrong "
            "moves | drift flagged | prior error (median) | network error (median) | result error (median) | "
            "calibrated error (max) | bound covers | s per log |",
            "|---|" + ("---|" if by else "") + "---|---|---|---|---|---|---|---|---|---|---|---|"]
    groups = [(d, k) for k in ((True, False) if by else (None,)) for d in levels]
    for deg, split in groups:
        rs = [r for r in runs if r["perturb_deg"] == deg and (split is None or bool(r.get(by, True)) == split)]
        n = {v: sum(r["verdict"] == v for r in rs) for v in ("calibrated", "confirmed", "inconclusive")}
        cal = [r for r in rs if r["verdict"] == "calibrated"]
        cov = [c for c in (covered(r) for r in rs) if c is not None]

        def med(key: str, sub: list[dict]) -> float:
            return float(np.median([r[key] for r in sub])) if sub else float("nan")

        worst = (f"{max(r['error_rot_deg'] for r in cal):.3f}° / {max(r['error_trans_m'] for r in cal):.4f} m"
                 if cal else "-")
        rows.append(
            "| " + ("" if split is None else f"{'on' if split else 'off'} | ") +
            f"{'true rig' if deg == 0 else f'{deg:g}° / {deg * 0.05:.2f} m'} | {len(rs)} | {n['calibrated']} | "
            f"{n['confirmed']} | {n['inconclusive']} | {sum(wrong(r) for r in rs)} | {sum(r['drift'] for r in rs)} | "
            f"{med('prior_rot_deg', rs):.2f}° / {med('prior_trans_m', rs):.3f} m | "
            f"{med('network_rot_deg', rs):.2f}° / {med('network_trans_m', rs):.3f} m | "
            f"{med('error_rot_deg', rs):.3f}° / {med('error_trans_m', rs):.4f} m | {worst} | "
            f"{sum(cov)}/{len(cov)} | {med('seconds', rs):.1f} |")
    return "\n".join(rows)


def camera_table(runs: list[dict], levels: list[float]) -> str:
    """Per prior: which cameras came out suspect, and which for their stamps (``cameras[].timing.off``), in how many
    runs; the delays of the cameras off against the median of the run's other cameras (ms; min to max), and the
    largest such offset of a camera not off."""
    rows = ["| prior | logs | suspect cameras (runs) | stamps off (runs) | their offset from the others (ms) | "
            "largest offset of the rest (ms) |", "|---|---|---|---|---|---|"]
    for deg in levels:
        rs = [r for r in runs if r["perturb_deg"] == deg]
        suspects = Counter(c for r in rs for c in r.get("suspects", []))
        off = Counter(c for r in rs for c in r.get("cameras_off", []))
        offsets, rest = [], []
        for r in rs:
            d = r.get("camera_delays_ms") or {}
            for c, v in d.items():
                ref = float(np.median([x for k, x in d.items() if k != c])) if len(d) > 1 else 0.0
                (offsets if c in r.get("cameras_off", []) else rest).append(v - ref)

        def counts(c: Counter, n: int = len(rs)) -> str:
            return ", ".join(f"{k} {v}/{n}" for k, v in sorted(c.items())) or "none"

        span = f"{min(offsets):+.1f} to {max(offsets):+.1f}" if offsets else "-"
        most = f"{max(rest, key=abs):+.1f}" if rest else "-"
        rows.append(f"| {'true rig' if deg == 0 else f'{deg:g}° / {deg * 0.05:.2f} m'} | {len(rs)} | "
                    f"{counts(suspects)} | {counts(off)} | {span} | {most} |")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
