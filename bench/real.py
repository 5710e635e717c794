"""The real-data benchmark: every real set in ``../shared/data/real/`` with a calibration, through the same
``calibrate`` users run, from the dataset's calibration and from priors perturbed around it.

    python bench/real.py [--real-data ../shared/data/real] [--draws 5] [--perturb 1,2,5] [--out real.json]
        [--only kitti_raw,dgp_scene_02,...] [--network] [--checkpoint CKPT] [--image-format jpeg|h264|h265|vp9]

Each set is turned into the project's own input first: a time-stamped sequence into an MCAP log written by the
project's writer (``calibbev.data.mcap_write``), a set without times into a frame folder
(``calibbev.data.files.write_frame_folder``); then it is calibrated from ``McapSource`` / ``FolderSource`` with the
default ``CalibrationOptions`` (only ``overlays`` off). Frames of a set whose calibration differs (KITTI object
frame 000000, the OpenCalib tools' samples) are separate sets. Priors: the dataset's calibration, then k° / k·0.05 m
in random directions (seeded) for each k of ``--perturb``, ``--draws`` each. Errors are against the dataset's
calibration (itself good to a few tenths of a degree). docs/RESULTS.md, "Real data", keeps the table.
``--image-format`` says how the MCAP logs store the images: JPEG (quality 95, the default) or a video stream.

``--network`` measures the network alone, the coarse stage that must bring a prior into the edge stage's basin:
``edge_align`` and ``per_camera`` off, and the table counts the draws whose network aggregate
(``network_rig_T_lidar``) lands within ``BASIN`` (5° / 0.25 m) of the dataset's calibration, with its median error
(docs/MODEL_CARD.md, "Real data"; ``--perturb 10`` is issue 17's 10° / 0.5 m).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from decision import covered, err, perturb, wrong  # noqa: E402  (a sibling benchmark's helpers)

BASIN = (5.0, 0.25)  # the edge stage's basin (docs/RESULTS.md): where the network has to land a prior


def _kitti_raw(real: Path) -> list:
    from calibbev.data.kitti_raw import KittiRawSource

    src = KittiRawSource(real / "kitti_raw_2011_09_26_seq")
    return [("kitti_raw_2011_09_26 (40 frames, 1 camera)", src.rig, list(src))]


def _kitti_object(real: Path) -> list:
    from calibbev.data.kitti import KittiObjectSource

    frames = []
    for split in ("training", "testing"):
        frames += list(KittiObjectSource(real / "kitti_object_openpcdet_pr653", split))
    return _by_rig("kitti_object", frames)


def _nuscenes(real: Path) -> list:
    import cv2

    from calibbev.data.frame import CameraImage, Frame, LidarSweep
    from calibbev.rig import Rig

    d = real / "nuscenes_mmdet3d_demo"
    rig = Rig.load(REPO / "rigs" / "nuscenes_n015.json")
    lid = rig.lidars[0].id
    pts = np.fromfile(glob.glob(str(d / "*__LIDAR_TOP__*.pcd.bin"))[0], np.float32).reshape(-1, 5)[:, :4].copy()
    images = {c.id: CameraImage(cv2.cvtColor(cv2.imread(glob.glob(str(d / f"*__{c.id}__*.jpg"))[0]),
                                             cv2.COLOR_BGR2RGB), 0) for c in rig.cameras}
    frame = Frame(timestamp_ns=0, images=images, clouds={lid: LidarSweep(pts, 0)}, gt_rig=rig, index=0)
    return [("nuscenes keyframe (1 frame, 6 cameras)", rig, [frame])]


def _dgp(real: Path) -> list:
    from calibbev.data.dgp import DgpSceneSource

    out = []
    for scene in sorted(p for p in (real / "dgp_ddad_test_scene").glob("scene_*") if p.is_dir()):
        src = DgpSceneSource(scene)
        frames = list(src)
        out.append((f"dgp {scene.name} ({len(frames)} frames, {len(src.rig.cameras)} cameras)", src.rig, frames))
    return out


def _opencalib(real: Path) -> list:
    from calibbev.data.opencalib import OpenCalibSource

    return _by_rig("opencalib", list(OpenCalibSource(real / "opencalib_samples")))


def _by_rig(name: str, frames: list) -> list:
    groups: dict[str, list] = {}
    rigs = {}
    for f in frames:
        key = f.gt_rig.to_json()
        groups.setdefault(key, []).append(f)
        rigs[key] = f.gt_rig
    out = []
    for k, (key, fs) in enumerate(sorted(groups.items(), key=lambda kv: -len(kv[1]))):
        for i, f in enumerate(fs):
            f.index = i
        out.append((f"{name} {'' if len(groups) == 1 else f'calibration {k + 1} '}({len(fs)} frames, "
                    f"{len(rigs[key].cameras)} camera(s))", rigs[key], fs))
    return out


SETS: dict[str, Callable[[Path], list]] = {"kitti_raw": _kitti_raw, "kitti_object": _kitti_object,
                                          "nuscenes": _nuscenes, "dgp": _dgp, "opencalib": _opencalib}


def as_source(name: str, rig, frames: list, tmp: Path, image_format: str = "jpeg"):
    """The set as the project's own input: an MCAP log when its frames carry distinct stamps (with the dataset's ego
    poses as ``/tf`` odometry when every frame has them), else a frame folder."""
    from calibbev.data.ego_motion import POSE_KEY
    from calibbev.data.files import write_frame_folder
    from calibbev.data.mcap_write import write_log
    from calibbev.engine import FolderSource, McapSource

    stamps = [f.timestamp_ns for f in frames]
    slug = "".join(ch if ch.isalnum() else "_" for ch in name)[:60]
    if len(set(stamps)) == len(stamps) and all(s > 0 for s in stamps):
        odometry = "odom" if all(POSE_KEY in (f.meta or {}) for f in frames) else None
        return McapSource(path=write_log(tmp / f"{slug}.mcap", rig, frames, image_format=image_format,
                                         jpeg_quality=95, odometry_frame=odometry))
    return FolderSource(path=write_frame_folder(tmp / slug, frames))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real-data", default=os.environ.get("CALIBBEV_REAL_DATA",
                                                          str(REPO.parent / "shared" / "data" / "real")))
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--perturb", default="1,2,5")
    ap.add_argument("--only", help=f"comma-separated subset of {', '.join(SETS)}")
    ap.add_argument("--out")
    ap.add_argument("--checkpoint", help="the network to measure (default: the shipped calibbev/weights one)")
    ap.add_argument("--network", action="store_true",
                    help="the network's aggregate alone (edge alignment off): how often it lands in the basin")
    ap.add_argument("--camera-stamps", choices=("auto", "checked", "trusted"), default="auto",
                    help="CalibrationOptions.camera_stamps (trusted: no camera-delay profile or timing check)")
    ap.add_argument("--image-format", choices=("jpeg", "h264", "h265", "vp9"), default="jpeg",
                    help="how the MCAP logs store the images (sets with times)")
    args = ap.parse_args()
    real = Path(args.real_data)
    if not real.is_dir():
        raise SystemExit(f"no real data at {real} (set --real-data or CALIBBEV_REAL_DATA)")

    from calibbev.engine import CalibrationOptions, McapSource, calibrate, load_model

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from decision import timing_fields  # (the sibling benchmark's: the result's camera-delay profile, flat)

    model = load_model(args.checkpoint)
    opts = CalibrationOptions(overlays=False, camera_stamps=args.camera_stamps,
                              **({"edge_align": False, "per_camera": False} if args.network else {}))
    levels = [0.0] + [float(x) for x in args.perturb.split(",")]
    runs = []
    with tempfile.TemporaryDirectory() as tmpdir:
        for key in (args.only.split(",") if args.only else SETS):
            for name, truth, frames in SETS[key](real):
                source = as_source(name, truth, frames, Path(tmpdir), args.image_format)
                lid = truth.lidars[0].id
                for deg in levels:
                    for draw in range(1 if deg == 0 else args.draws):
                        prior = perturb(truth, lid, deg, np.random.default_rng([draw, int(deg * 10)]))
                        t0 = time.perf_counter()
                        res = calibrate(prior, source, opts, model=model)
                        lr = res.lidars[0]
                        gt = truth.base_T(lid)
                        e, ep = err(np.array(lr.rig_T_lidar), gt), err(prior.base_T(lid), gt)
                        u = lr.uncertainty
                        run = {"set": name, "perturb_deg": deg, "draw": draw, "verdict": lr.verdict,
                               "image_format": args.image_format if isinstance(source, McapSource) else None,
                               "drift": lr.drift, "error_rot_deg": e[0], "error_trans_m": e[1],
                               "prior_rot_deg": ep[0], "prior_trans_m": ep[1], "bound_rot_deg": u.bound_rot_deg,
                               "bound_trans_m": u.bound_trans_m, "frames": res.frames_total,
                               "seconds": time.perf_counter() - t0, "reason": lr.verdict_reason,
                               "cameras": {c.camera_id: c.status for c in lr.cameras},
                               "motion": [w for w in lr.warnings if w.startswith("ego-motion")],
                               "camera_stamps": args.camera_stamps, **timing_fields(lr)}
                        if lr.network_rig_T_lidar is not None:
                            en = err(np.array(lr.network_rig_T_lidar), gt)
                            run.update(network_rot_deg=en[0], network_trans_m=en[1],
                                       network_in_basin=en[0] <= BASIN[0] and en[1] <= BASIN[1],
                                       frames_out_of_range=lr.frames_out_of_range)
                        runs.append(run)
                        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in run.items()}),
                              file=sys.stderr, flush=True)
    print(network_table(runs) if args.network else table(runs))
    if args.out:
        Path(args.out).write_text(json.dumps(runs, indent=1) + "\n")


def _groups(runs: list[dict]):
    """``(set, perturbation, runs, the prior's words)`` for each set and prior level, in the order they ran."""
    for name in dict.fromkeys(r["set"] for r in runs):
        for deg in dict.fromkeys(r["perturb_deg"] for r in runs if r["set"] == name):
            rs = [r for r in runs if r["set"] == name and r["perturb_deg"] == deg]
            yield name, rs, "dataset calibration" if deg == 0 else f"{deg:g}° / {deg * 0.05:.2f} m"


def _medians(rs: list[dict], *keys: str) -> dict[str, float]:
    return {k: float(np.median([r[k] for r in rs])) for k in keys}


def table(runs: list[dict]) -> str:
    rows = ["| set | prior | runs | calibrated | confirmed | inconclusive | wrong | drift | prior error (median) | "
            "result error (median) | bound covers | frames | s per run |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, rs, prior in _groups(runs):
        n = {v: sum(r["verdict"] == v for r in rs) for v in ("calibrated", "confirmed", "inconclusive")}
        cov = [c for c in (covered(r) for r in rs) if c is not None]
        med = _medians(rs, "prior_rot_deg", "prior_trans_m", "error_rot_deg", "error_trans_m", "seconds")
        rows.append(
            f"| {name} | {prior} | {len(rs)} | "
            f"{n['calibrated']} | {n['confirmed']} | {n['inconclusive']} | {sum(wrong(r) for r in rs)} | "
            f"{sum(r['drift'] for r in rs)} | {med['prior_rot_deg']:.2f}° / {med['prior_trans_m']:.3f} m | "
            f"{med['error_rot_deg']:.2f}° / {med['error_trans_m']:.3f} m | {sum(cov)}/{len(cov)} | "
            f"{rs[0]['frames']} | {med['seconds']:.1f} |")
    return "\n".join(rows)


def network_table(runs: list[dict]) -> str:
    """The network alone: per set and prior, the draws whose aggregate lands in the basin, and its median error."""
    rows = ["| set | prior | runs | network in basin (≤ 5° / 0.25 m) | prior error (median) | network error (median) "
            "| network error (best) | frames out of range | frames | s per run |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for name, rs, prior in _groups([r for r in runs if "network_rot_deg" in r]):
        med = _medians(rs, "prior_rot_deg", "prior_trans_m", "network_rot_deg", "network_trans_m", "seconds")
        best = min(rs, key=lambda r: r["network_rot_deg"])
        rows.append(
            f"| {name} | {prior} | {len(rs)} | {sum(r['network_in_basin'] for r in rs)} | "
            f"{med['prior_rot_deg']:.2f}° / {med['prior_trans_m']:.3f} m | "
            f"{med['network_rot_deg']:.2f}° / {med['network_trans_m']:.3f} m | "
            f"{best['network_rot_deg']:.2f}° / {best['network_trans_m']:.3f} m | "
            f"{sum(r['frames_out_of_range'] for r in rs)} | {rs[0]['frames']} | {med['seconds']:.1f} |")
    return "\n".join(rows)


if __name__ == "__main__":
    main()
