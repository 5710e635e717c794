"""The figure of docs/SIMULATOR.md's "Realism options and domain randomisation": one camera of the synthetic rig,
rendered by the default configuration and with the realism options on, with the LiDAR projected into it.

    .venv/bin/python bench/sim_realism_figure.py [--rig RIG] [--camera cam_front] [--seed 3] [--out PNG]

Top row: the image (left: default SimConfig; right: vignetting, Gaussian and motion blur, the ego hood). Bottom row:
the same images with the LiDAR's returns drawn at their projection, coloured by intensity (left: the default 32-beam
pattern; right: the HDL-64E preset with glass, range and grazing dropout and per-beam gains). Noise is off in both so
that only the options differ.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, HoodConfig, SimConfig
from calibbev.sim.scene import StreetScene
from calibbev.sim.simulate import render_frame

REALISM = {"vignetting": 0.6, "blur_sigma_px": 0.8, "motion_blur_px": 3.0, "hood": HoodConfig(),
           "lidar": BeamPattern.hdl64(), "glass_dropout": 0.8, "range_dropout": 0.4, "grazing_dropout": 0.5,
           "beam_gain_jitter": 0.25}


def overlay(image: np.ndarray, points: np.ndarray, rig: Rig, cam: str, lidar: str) -> np.ndarray:
    """``image (H, W, 3)`` RGB with the LiDAR ``points (P, 4)`` drawn where they project, by intensity rank (turbo),
    far points first so near ones stay on top."""
    intr = rig.sensor(cam).intrinsics
    assert intr is not None
    cam_T_lidar = np.linalg.inv(rig.base_T(cam)) @ rig.base_T(lidar)
    p = points[:, :3] @ cam_T_lidar[:3, :3].T + cam_T_lidar[:3, 3]
    front = p[:, 2] > 0.5
    p, inten = p[front], points[front, 3]
    u = intr.fx * p[:, 0] / p[:, 2] + intr.cx
    v = intr.fy * p[:, 1] / p[:, 2] + intr.cy
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    u, v, z, inten = u[inside], v[inside], p[inside, 2], inten[inside]
    rank = np.argsort(np.argsort(inten)) / max(len(inten) - 1, 1)
    colours = cv2.applyColorMap((rank * 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    out = (image * 0.6).astype(np.uint8)
    for i in np.argsort(-z):
        cv2.circle(out, (round(float(u[i])), round(float(v[i]))), 1, tuple(int(c) for c in colours[i]), -1)
    return out


def label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.rectangle(out, (0, 0), (9 * len(text) + 12, 24), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default="rigs/synthetic_surround6.json")
    ap.add_argument("--camera", default="cam_front")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--time", type=float, default=2.0, help="scene time of the frame (s)")
    ap.add_argument("--out", default="docs/images/sim_realism.jpg")
    args = ap.parse_args(argv)
    rig = Rig.load(args.rig)
    if args.camera not in {c.id for c in rig.cameras}:
        print(f"error: {args.camera!r} is not a camera of {args.rig}", file=sys.stderr)
        return 2
    lidar = rig.lidars[0].id
    scene = StreetScene(args.seed)
    pose = scene.trajectory.pose(args.time)
    base = SimConfig().noiseless()
    tiles = []
    for cfg, name_img, name_pts in ((base, "default", "default 32-beam LiDAR"),
                                    (base.replace(**REALISM), "vignetting + blur + motion blur + hood",
                                     "HDL-64E preset, glass/range/grazing dropout, beam gains")):
        f = render_frame(scene, rig, pose, time_s=args.time, config=cfg)
        img = f.images[args.camera].image
        tiles.append((label(img, name_img), label(overlay(img, f.clouds[lidar].points, rig, args.camera, lidar),
                                                  name_pts)))
    sheet = np.concatenate([np.concatenate([tiles[0][0], tiles[1][0]], axis=1),
                            np.concatenate([tiles[0][1], tiles[1][1]], axis=1)], axis=0)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] if out.suffix.lower() in (".jpg", ".jpeg") else \
        [cv2.IMWRITE_PNG_COMPRESSION, 9]
    if not cv2.imwrite(str(out), np.ascontiguousarray(sheet[:, :, ::-1]), params):
        print(f"error: could not write {out}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
