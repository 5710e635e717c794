"""How long the engine's selection takes to read a frame folder, eager against deferred pictures.

    python bench/folder_read.py [--real-data ../shared/data/real] [--repeat 40] [--max-frames 50]

The DGP scene_02 sample (3 frames of six 1936x1216 cameras and a LiDAR) is written ``--repeat`` times over as a frame
folder of named files (JPEG quality 95 and float32 ``.bin``, stamps moved on by a period each time), then read
through ``calibbev.engine.selection.select_frames`` as ``calibrate`` reads it: once decoding every picture as its
frame is read, once with ``OpenedSource.deferred_pictures()``, which decodes only the kept frames' pictures
(docs/DATA_READERS.md, "Deferred decoding"). Prints the seconds of each and checks that both keep the same frames
with the same pixels.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real-data", default=os.environ.get("CALIBBEV_REAL_DATA",
                                                          str(REPO.parent / "shared" / "data" / "real")))
    ap.add_argument("--repeat", type=int, default=40)
    ap.add_argument("--max-frames", type=int, default=50)
    args = ap.parse_args()

    from calibbev.data.dgp import DgpSceneSource
    from calibbev.engine import CalibrationOptions, FolderSource, open_source
    from calibbev.engine.selection import select_frames

    src = DgpSceneSource(Path(args.real_data) / "dgp_ddad_test_scene" / "scene_02")
    rig, base = src.rig, list(src)
    period = base[-1].timestamp_ns - base[0].timestamp_ns + 100_000_000
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "frames"
        folder.mkdir()
        t0 = time.perf_counter()
        size = 0
        for k in range(args.repeat):
            for i, f in enumerate(base):
                idx, shift = k * len(base) + i, k * period
                for cid, im in f.images.items():
                    ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(im.image[:, :, ::-1]),
                                           [cv2.IMWRITE_JPEG_QUALITY, 95])
                    assert ok
                    p = folder / f"{cid}__{idx:06d}__{im.stamp_ns + shift}.jpg"
                    p.write_bytes(jpg.tobytes())
                    size += p.stat().st_size
                for lid, sw in f.clouds.items():
                    p = folder / f"{lid}__{idx:06d}__{sw.stamp_ns + shift}.bin"
                    p.write_bytes(sw.points.astype("<f4").tobytes())
                    size += p.stat().st_size
        n = args.repeat * len(base)
        print(f"wrote {n} frames of {len(rig.cameras)} cameras ({size / 2**20:.0f} MiB) in "
              f"{time.perf_counter() - t0:.1f} s")
        opts = CalibrationOptions(max_frames=args.max_frames)
        lidars = [rig.lidars[0].id]
        out = {}
        for mode in ("eager", "deferred"):
            opened = open_source(FolderSource(path=folder), rig)
            t0 = time.perf_counter()
            if mode == "deferred":
                with opened.deferred_pictures():
                    sel = select_frames(opened, rig, lidars, opts)
            else:
                sel = select_frames(opened, rig, lidars, opts)
            out[mode] = (time.perf_counter() - t0, sel)
            print(f"{mode:9s}: read {sel.seen} frames, kept {len(sel.frames)}, {out[mode][0]:.2f} s")
        a, b = out["eager"][1], out["deferred"][1]
        assert [f.index for f in a.frames] == [f.index for f in b.frames]
        for fa, fb in zip(a.frames, b.frames, strict=True):
            for cid, im in fa.images.items():
                assert np.array_equal(im.image, fb.images[cid].image)
        print(f"| {n} frames, {size / 2**20:.0f} MiB | {out['eager'][0]:.2f} | {out['deferred'][0]:.2f} |")


if __name__ == "__main__":
    main()
