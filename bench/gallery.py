"""Overlay gallery: a rig's calibration as "result" next to a prior moved by 2° / 0.1 m, on real frames.

    python bench/gallery.py [--real-data ../shared/data/real] [--out docs/images]
    python bench/gallery.py --rig RIG.json (--frames DIR [--point-fields 5] | --log LOG.mcap) --out DIR
        [--prior-rig PRIOR.json] [--lidar ID] [--frame K] [--cameras ID ...] [--colour-by intensity] [--stem NAME]

Without a source it regenerates the images of docs/RESULTS.md ("Overlays"): a KITTI object frame
(``calibbev.data.kitti.KittiObjectSource``) coloured by depth and by intensity, and the nuScenes keyframe (the six
cameras as a contact sheet, and CAM_FRONT side by side). With ``--rig`` and a frame folder or MCAP log it draws the
``--frame``-th frame of that source (the rig's pose of the LiDAR as result; the prior is ``--prior-rig``'s, or the
rig's moved by ``--rot-deg`` about a random axis and ``--trans-m`` along a random direction, ``--seed``).

Images are JPEGs kept under ``--max-kb`` (the quality is lowered until they fit), panels at ``--panel-width`` px
and sheet tiles at ``--tile-width`` px, points redrawn at that size (``calibbev.overlays``).
"""

from __future__ import annotations

import argparse
import glob
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def perturb(rig_T_lidar: np.ndarray, rot_deg: float, trans_m: float, seed: int = 0) -> np.ndarray:
    """``rig_T_lidar`` turned by ``rot_deg`` about a random axis through the LiDAR and moved ``trans_m`` along a
    random direction (both in the rig frame): the geodesic change is exactly ``rot_deg`` / ``trans_m``."""
    rng = np.random.default_rng(seed)
    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    rvec = (np.radians(rot_deg) * axis).reshape(3, 1)
    R = cv2.Rodrigues(rvec)[0]
    out = np.array(rig_T_lidar, dtype=np.float64)
    out[:3, :3] = R @ out[:3, :3]
    out[:3, 3] += trans_m * direction
    return out


def write_jpeg(path: Path, rgb: np.ndarray, max_kb: int = 400) -> Path:
    """``rgb`` as a JPEG at the highest quality (90 down to 40) under ``max_kb``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    for q in range(90, 39, -5):
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, q, cv2.IMWRITE_JPEG_OPTIMIZE, 1])
        if not ok:
            raise SystemExit(f"could not encode {path}")
        if len(buf) <= max_kb * 1024 or q == 40:
            path.write_bytes(buf.tobytes())
            print(f"{path}  {rgb.shape[1]}x{rgb.shape[0]}  q{q}  {len(buf) / 1024:.0f} kB")
            return path
    raise AssertionError("unreachable")


def render(rig, frames: Iterable, out_dir: Path, stem: str, *, prior_rig=None, lidar_id: str | None = None,
           frame_k: int = 0, cameras: list[str] | None = None, colour_by: str = "depth", sheet: bool = True,
           pairs: bool = True, rot_deg: float = 2.0, trans_m: float = 0.1, seed: int = 0, panel_width: int = 960,
           tile_width: int = 640, max_kb: int = 400, max_depth_m: float = 40.0, note: str | None = None,
           result_title: str = "result") -> list[Path]:
    """Draw frame ``frame_k`` of ``frames`` for ``rig`` (result) against ``prior_rig`` (or the perturbed rig) and
    write ``<stem>_sheet.jpg`` and ``<stem>_<camera>.jpg``; return the paths."""
    from calibbev.overlays import render_overlays

    frame = None
    for k, f in enumerate(frames):
        if k == frame_k:
            frame = f
            break
    if frame is None:
        raise SystemExit(f"the source has no frame {frame_k}")
    lid = lidar_id or next(iter(frame.clouds))
    result = rig.base_T(lid)
    prior = prior_rig.base_T(lid) if prior_rig is not None else perturb(result, rot_deg, trans_m, seed)
    prior_title = "prior" if prior_rig is not None else f"prior (moved {rot_deg:g} deg / {trans_m:g} m)"
    drawn = render_overlays(rig, frame, lid, prior, result, max_depth_m, colour_by=colour_by, panel_width=panel_width,
                            tile_width=tile_width, titles=(prior_title, result_title), title=note,
                            cameras=cameras)
    if drawn.sheet is None:
        raise SystemExit(f"frame {frame_k} has none of the rig's cameras")
    paths = []
    if sheet:
        paths.append(write_jpeg(out_dir / f"{stem}_sheet.jpg", drawn.sheet, max_kb))
    if pairs:
        for cid, img in drawn.pairs.items():
            paths.append(write_jpeg(out_dir / f"{stem}_{cid}.jpg", img, max_kb))
    return paths


def nuscenes_frame(real: Path):
    """The nuScenes keyframe of mmdetection3d's demo with ``rigs/nuscenes_n015.json`` (as the tests load it)."""
    from calibbev.data.frame import CameraImage, Frame, LidarSweep
    from calibbev.rig import Rig

    d = real / "nuscenes_mmdet3d_demo"
    rig = Rig.load(REPO / "rigs" / "nuscenes_n015.json")
    lid = rig.lidars[0].id
    pts = np.fromfile(glob.glob(str(d / "*__LIDAR_TOP__*.pcd.bin"))[0], np.float32).reshape(-1, 5)[:, :4].copy()
    images = {c.id: cv2.cvtColor(cv2.imread(glob.glob(str(d / f"*__{c.id}__*.jpg"))[0]), cv2.COLOR_BGR2RGB)
              for c in rig.cameras}
    frame = Frame(timestamp_ns=0, images={k: CameraImage(v, 0) for k, v in images.items()},
                  clouds={lid: LidarSweep(pts, 0)}, index=0)
    return rig, frame


def default_gallery(real: Path, out: Path, args: argparse.Namespace) -> list[Path]:
    from calibbev.data.kitti import KittiObjectSource

    kw = {"rot_deg": args.rot_deg, "trans_m": args.trans_m, "seed": args.seed, "max_kb": args.max_kb,
          "tile_width": args.tile_width, "result_title": "result (dataset calibration)"}
    paths = []
    src = KittiObjectSource(real / "kitti_object_openpcdet_pr653", frame_ids=[args.kitti_frame])
    for colour_by in ("depth", "intensity"):
        frames = list(src)
        paths += render(frames[0].gt_rig or src.rig, frames, out, f"overlay_kitti_{args.kitti_frame}_{colour_by}",
                        colour_by=colour_by, sheet=False, panel_width=1242, note=f"KITTI {args.kitti_frame}", **kw)
    rig, frame = nuscenes_frame(real)
    paths += render(rig, [frame], out, "overlay_nuscenes", sheet=True, pairs=False, note="nuScenes n015", **kw)
    paths += render(rig, [frame], out, "overlay_nuscenes", sheet=False, cameras=["CAM_FRONT"],
                    panel_width=args.panel_width, **kw)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real-data", default=os.environ.get("CALIBBEV_REAL_DATA", str(REPO.parent / "shared" / "data"
                                                                                   / "real")))
    ap.add_argument("--out", default=str(REPO / "docs" / "images"))
    ap.add_argument("--kitti-frame", default="000002", help="KITTI object training frame of the default gallery")
    ap.add_argument("--rig", help="the result rig (with --frames or --log): draw that source instead")
    ap.add_argument("--prior-rig", help="the prior rig (default: --rig moved by --rot-deg / --trans-m)")
    ap.add_argument("--frames", help="a frame folder (calibbev.data.files.FolderFrameSource)")
    ap.add_argument("--point-fields", type=int, choices=(4, 5), default=4)
    ap.add_argument("--log", help="an MCAP log (calibbev.data.mcap_frames.McapFrameSource)")
    ap.add_argument("--lidar", help="LiDAR id (default: the frame's first sweep)")
    ap.add_argument("--frame", type=int, default=0, help="which frame of the source (0-based)")
    ap.add_argument("--cameras", nargs="*", help="only these cameras")
    ap.add_argument("--colour-by", choices=("depth", "intensity"), default="depth")
    ap.add_argument("--stem", default="overlay")
    ap.add_argument("--rot-deg", type=float, default=2.0)
    ap.add_argument("--trans-m", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--panel-width", type=int, default=960)
    ap.add_argument("--tile-width", type=int, default=480,
                    help="sheet tile width (the engine draws 640 px; 480 keeps the 6-camera sheet under 400 kB)")
    ap.add_argument("--max-kb", type=int, default=400)
    args = ap.parse_args()
    from calibbev.errors import CalibBEVError

    try:
        run(args)
    except CalibBEVError as e:
        raise SystemExit(f"error: {e}") from None


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    if args.rig is None:
        real = Path(args.real_data)
        if not real.is_dir():
            raise SystemExit(f"no real data at {real} (--real-data, or give --rig with --frames / --log)")
        default_gallery(real, out, args)
        return
    from calibbev.rig import Rig

    rig = Rig.load(args.rig)
    if args.log:
        from calibbev.data.mcap_frames import McapFrameSource

        frames = McapFrameSource(args.log, rig)
    elif args.frames:
        from calibbev.data.files import FolderFrameSource

        frames = FolderFrameSource(args.frames, rig, point_fields=args.point_fields, on_nonfinite="drop")
    else:
        raise SystemExit("--rig needs --frames or --log")
    render(rig, frames, out, args.stem, prior_rig=Rig.load(args.prior_rig) if args.prior_rig else None,
           lidar_id=args.lidar, frame_k=args.frame, cameras=args.cameras, colour_by=args.colour_by,
           rot_deg=args.rot_deg, trans_m=args.trans_m, seed=args.seed, panel_width=args.panel_width,
           tile_width=args.tile_width, max_kb=args.max_kb)


if __name__ == "__main__":
    main()
