"""Regenerate the example rigs and the rig JSON Schema in this folder.

    python rigs/make_examples.py [--real ../shared/data/real]

* ``rig.schema.json``: from the pydantic models (``tests/calibbev/test_rig.py`` fails when it is stale).
* ``kitti_2011_09_26.json``: from ``kitti_object_openpcdet_pr653/training/calib/000001.txt``
  (the 2011_09_26 calibration).
* ``nuscenes_n015.json``: from ``nuscenes_mmdet3d_demo/calib_from_pkl.json`` (cam2ego, lidar2ego, cam2img).
* ``synthetic_surround6.json``: a nuScenes-like 6-camera surround rig (640x320 images) with one top LiDAR, for the
  simulator. Its placements are rounded nuScenes n015 values; its LiDAR is yawed by -90° as nuScenes' LIDAR_TOP is.
* ``synthetic_dual_lidar.json``: the same rig with a second LiDAR, ``lidar_front``, on the roof's front edge (not
  yawed), for multi-LiDAR rigs (``SimConfig.lidar_offset_ns`` sweeps it at another instant than ``lidar_top``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from calibbev.data.kitti_calib import read_calib_file, rig_from_kitti_calib
from calibbev.geometry import VOL_R_RIG, euler_zyx_to_matrix, make_se3
from calibbev.rig import Extrinsic, Intrinsics, Rig, Sensor, rig_json_schema

HERE = Path(__file__).resolve().parent

# Optical frame (x right, y down, z forward) to REP-103 (x forward, y left, z up): base_R_optical for a camera
# looking along base x.
BASE_R_OPTICAL = VOL_R_RIG.T


def kitti(real: Path) -> Rig:
    root = real / "kitti_object_openpcdet_pr653" / "training"
    calib = read_calib_file(root / "calib" / "000001.txt")
    h, w = cv2.imread(str(root / "image_2" / "000001.png")).shape[:2]
    rig = rig_from_kitti_calib(calib, {"P2": (w, h)}, name="kitti-2011_09_26")
    return rig.model_copy(update={"metadata": {
        "source": "KITTI object training/000001 calib (= KITTI raw 2011_09_26 calib_velo_to_cam), "
                  "via OpenPCDet PR #653 sample data; CC BY-NC-SA 3.0",
        "lidar_model": "Velodyne HDL-64E"}})


def nuscenes(real: Path) -> Rig:
    data = json.loads((real / "nuscenes_mmdet3d_demo" / "calib_from_pkl.json").read_text())
    sensors = [Sensor(id="LIDAR_TOP", type="lidar", frame_id="LIDAR_TOP", topic="/LIDAR_TOP",
                      extrinsic=Extrinsic.from_matrix("base_link", np.array(data["lidar2ego"]), "calibrated"))]
    for cam in ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT"):
        c = data["cameras"][cam]
        sensors.append(Sensor(
            id=cam, type="camera", frame_id=cam, topic=f"/{cam}/image_rect_compressed",
            camera_info_topic=f"/{cam}/camera_info",
            intrinsics=Intrinsics.from_K(np.array(c["cam2img"]), width=c["width"], height=c["height"]),
            extrinsic=Extrinsic.from_matrix("base_link", np.array(c["cam2ego"]), "calibrated")))
    return Rig(name="nuscenes-n015", base_frame="base_link", sensors=sensors, metadata={
        "source": "nuScenes v1.0-mini n015-2018-07-24-11-22-45+0800 calibrated_sensor (via mmdetection3d demo); "
                  "CC BY-NC-SA 4.0", "lidar_model": "Velodyne HDL-32E"})


def synthetic() -> Rig:
    W, H = 640, 320
    # (id, x, y, z, yaw deg, fx): nuScenes-like placements; back camera wider, as nuScenes' CAM_BACK is.
    cams = [("cam_front", 1.70, 0.00, 1.51, 0.0, 500.0), ("cam_front_left", 1.52, 0.49, 1.51, 55.0, 500.0),
            ("cam_front_right", 1.52, -0.49, 1.51, -55.0, 500.0), ("cam_back", 0.03, 0.00, 1.57, 180.0, 330.0),
            ("cam_back_left", 1.04, 0.48, 1.56, 110.0, 500.0), ("cam_back_right", 1.04, -0.48, 1.56, -110.0, 500.0)]
    sensors = []
    for cid, x, y, z, yaw, f in cams:
        base_R_cam = euler_zyx_to_matrix(np.array([0.0, 0.0, np.deg2rad(yaw)])) @ BASE_R_OPTICAL
        sensors.append(Sensor(
            id=cid, type="camera", frame_id=f"{cid}_optical", topic=f"/{cid}/image/compressed",
            camera_info_topic=f"/{cid}/camera_info",
            intrinsics=Intrinsics(width=W, height=H, fx=f, fy=f, cx=W / 2, cy=H / 2),
            extrinsic=Extrinsic.from_matrix("base_link", make_se3(base_R_cam, np.array([x, y, z])), "cad")))
    base_R_lidar = euler_zyx_to_matrix(np.array([0.0, 0.0, np.deg2rad(-90.0)]))
    base_T_lidar = make_se3(base_R_lidar, np.array([0.94, 0.0, 1.84]))
    sensors.append(Sensor(id="lidar_top", type="lidar", frame_id="lidar_top", topic="/lidar_top/points",
                          extrinsic=Extrinsic.from_matrix("base_link", base_T_lidar, "cad")))
    return Rig(name="synthetic-surround6", base_frame="base_link", sensors=sensors,
               metadata={"source": "calibbev rigs/make_examples.py (synthetic, nuScenes-like)", "lidar_beams": 32})


def synthetic_dual_lidar() -> Rig:
    base = synthetic()
    front = Sensor(id="lidar_front", type="lidar", frame_id="lidar_front", topic="/lidar_front/points",
                   extrinsic=Extrinsic.from_matrix("base_link", make_se3(np.eye(3), np.array([1.90, 0.0, 1.95])),
                                                   "cad"))
    return base.model_copy(update={"name": "synthetic-dual-lidar", "sensors": [*base.sensors, front],
                                   "metadata": {**base.metadata, "source": "calibbev rigs/make_examples.py "
                                                "(synthetic, nuScenes-like, a second LiDAR on the roof's front)"}})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", type=Path, default=HERE.parent.parent / "shared" / "data" / "real")
    args = ap.parse_args()
    (HERE / "rig.schema.json").write_text(json.dumps(rig_json_schema(), indent=2) + "\n")
    synthetic().save(HERE / "synthetic_surround6.json")
    synthetic_dual_lidar().save(HERE / "synthetic_dual_lidar.json")
    if args.real.is_dir():
        kitti(args.real).save(HERE / "kitti_2011_09_26.json")
        nuscenes(args.real).save(HERE / "nuscenes_n015.json")
    else:
        print(f"{args.real} not found: kept the committed KITTI and nuScenes rigs")


if __name__ == "__main__":
    main()
