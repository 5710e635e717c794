"""The review log (calibbev.review_log, docs/FOXGLOVE.md): read back with mcap's readers and decoded with the Foxglove
protobuf schemas, it holds the topics and schemas it promises, both poses of every LiDAR in ``/tf_static`` (equal to
the result's), one annotation message per camera per frame and pose whose points are where an independent projection
puts them, the cameras' calibrations, and stays within its bounds; broken inputs are clear errors that leave no file
behind."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_rig import draft_rig_from_log
from calibbev.data.mcap_write import write_log
from calibbev.data.preprocess import distort_points
from calibbev.errors import BadInputError, CorruptFileError, InsufficientDataError, NotFoundError
from calibbev.geometry import se3_inverse
from calibbev.results import (
    CalibrationResult,
    CameraDiagnostics,
    FrameRef,
    LidarResult,
    ModelInfo,
    RotTrans,
    Uncertainty,
    pose_fields,
)
from calibbev.review_log import (
    COLOUR_MAPS,
    REVIEW_METADATA_NAME,
    ReviewOptions,
    _points_field,
    annotation_topic,
    calibration_topic,
    cloud_topic,
    export_review_log,
    foxglove_layout,
    image_topic,
    load_result,
    project_to_image,
    write_review_log,
)
from calibbev.rig import Rig
from calibbev.viz import depth_colours
from tests.calibbev.data.mcap_testlib import make_frames, small_rig

N_FRAMES = 6
PLUMB = [-0.05, 0.01, 0.001, -0.002, 0.0]  # mild barrel: monotonic far beyond the image
FISHEYE = [0.05, -0.01, 0.002, -0.0005]
REPO = Path(__file__).resolve().parents[2]


def _rig(rigs_dir: Path, width: int = 160, height: int = 120) -> Rig:
    """The synthetic surround rig, small, with a plumb_bob and an equidistant camera and a second LiDAR."""
    d = small_rig(rigs_dir, width, height).to_dict()
    cams = [s for s in d["sensors"] if s["type"] == "camera"]
    cams[1]["intrinsics"].update(distortion_model="plumb_bob", D=PLUMB)
    cams[2]["intrinsics"].update(distortion_model="equidistant", D=FISHEYE)
    top = next(s for s in d["sensors"] if s["id"] == "lidar_top")
    rear = json.loads(json.dumps(top))
    rear.update(id="lidar_rear", frame_id="lidar_rear", topic="/lidar_rear/points")
    rear["extrinsic"]["translation"] = {"x": -1.0, "y": 0.0, "z": 1.2}
    d["sensors"].append(rear)
    return Rig.parse(d)


def _moved(T: np.ndarray, rot_deg: float, trans_m: float) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3] = Rotation.from_euler("zyx", [rot_deg, 0.5 * rot_deg, 0.0], degrees=True).as_matrix()
    D[:3, 3] = [trans_m, -0.5 * trans_m, 0.2 * trans_m]
    return T @ D


def make_result(rig: Rig, estimates: dict[str, np.ndarray], frames: list[Frame]) -> CalibrationResult:
    """A result of ``rig`` (the prior) with ``estimates`` (lidar id -> rig_T_lidar), as the engine writes it."""
    lidars = []
    for lid, est in estimates.items():
        m, t, q = pose_fields(est)
        cams = [CameraDiagnostics(camera_id=c.id, cam_T_lidar=(se3_inverse(rig.base_T(c.id)) @ est).tolist(),
                                  status="ok", message="", points_in_view=1, coverage=0.1) for c in rig.cameras]
        lidars.append(LidarResult(lidar_id=lid, rig_T_lidar=m, translation=t, rotation=q,
                                  uncertainty=Uncertainty(rot_deg=0.0, trans_m=0.0),
                                  prior_rig_T_lidar=rig.base_T(lid).tolist(),
                                  delta_from_prior=RotTrans(rot_deg=1.0, trans_m=0.1), drift=True,
                                  frames_used=len(frames), frames_rejected=0, cameras=cams, verdict="calibrated"))
    return CalibrationResult(rig_name=rig.name, lidars=lidars, frames=[FrameRef.of(f) for f in frames],
                             model=ModelInfo(id="t", preset="lite", version="0", checkpoint_sha256="0" * 64))


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return _rig(rigs_dir)


@pytest.fixture(scope="module")
def frames(rig) -> list[Frame]:
    return make_frames(rig, N_FRAMES, seed=5, n_points=6000)


@pytest.fixture(scope="module")
def result(rig, frames) -> CalibrationResult:
    return make_result(rig, {"lidar_top": _moved(rig.base_T("lidar_top"), 2.0, 0.1),
                             "lidar_rear": _moved(rig.base_T("lidar_rear"), -1.0, 0.05)}, frames)


@pytest.fixture(scope="module")
def review(tmp_path_factory, rig, frames, result) -> Path:
    out = tmp_path_factory.mktemp("review") / "review.mcap"
    write_review_log(out, rig, frames, result, ReviewOptions(max_annotation_points=100_000))
    return out


def read(path: Path) -> list[tuple[str, str, int, object]]:
    """``(topic, schema name, log time, decoded protobuf)`` of every message, in file order."""
    out = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            out.append((channel.topic, schema.name, message.log_time, decoded))
    return out


def by_topic(msgs) -> dict[str, list]:
    d: dict[str, list] = {}
    for topic, _, _, m in msgs:
        d.setdefault(topic, []).append(m)
    return d


def _ns(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def test_topics_schemas_and_one_message_per_camera_per_frame(review, rig, frames, result):
    msgs = read(review)
    schemas = {t: s for t, s, _, _ in msgs}
    lids = [lr.lidar_id for lr in result.lidars]
    want = {"/tf_static": "foxglove.FrameTransforms"}
    for c in rig.cameras:
        want[image_topic(c.id)] = "foxglove.CompressedImage"
        want[calibration_topic(c.id)] = "foxglove.CameraCalibration"
        for lid in lids:
            for pose in ("prior", "estimate"):
                want[annotation_topic(c.id, lid, pose)] = "foxglove.ImageAnnotations"
    for lid in lids:
        want[cloud_topic(lid)] = "foxglove.PointCloud"
    assert schemas == want
    counts = {t: len(v) for t, v in by_topic(msgs).items()}
    assert counts.pop("/tf_static") == 1
    assert set(counts.values()) == {N_FRAMES}, counts  # every frame has every camera and LiDAR here
    # stamps: images, calibrations and annotations at the image's stamp; clouds at the sweep's; log time = stamp
    for topic, _, log_time, m in msgs:
        assert log_time == _ns(m.transforms[0].timestamp if topic == "/tf_static" else m.timestamp)
    stamps = {(t, log_time) for t, _, log_time, _ in msgs}
    for f in frames:
        for c, im in f.images.items():
            assert (image_topic(c), im.stamp_ns) in stamps and (annotation_topic(c, "lidar_rear", "prior"),
                                                                im.stamp_ns) in stamps
        assert (cloud_topic("lidar_top"), f.clouds["lidar_top"].stamp_ns) in stamps
    times = [log_time for _, _, log_time, _ in msgs]
    assert times == sorted(times) and times[0] == min(min(im.stamp_ns for im in f.images.values()) for f in frames)
    # the repo's own reader sees a complete log of the kinds it knows
    inv = open_log(review).inventory()
    assert inv.complete and inv.summary_present
    kinds = {t.name: t.kind for t in inv.topics}
    assert kinds[image_topic("cam_front")] == "image" and kinds[calibration_topic("cam_front")] == "camera_info"
    assert kinds[cloud_topic("lidar_top")] == "cloud" and kinds["/tf_static"] == "tf"
    meta = {}
    with open(review, "rb") as f:
        for rec in make_reader(f).iter_metadata():
            meta[rec.name] = rec.metadata
    stored = CalibrationResult.model_validate_json(meta[REVIEW_METADATA_NAME]["result"])
    assert stored == result and json.loads(meta[REVIEW_METADATA_NAME]["frames"]) == [f.timestamp_ns for f in frames]


def _matrix(tf) -> np.ndarray:
    """``parent_T_child`` of a Foxglove FrameTransform (translation, quaternion x y z w), by scipy."""
    T = np.eye(4)
    q = tf.rotation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = [tf.translation.x, tf.translation.y, tf.translation.z]
    return T


def test_tf_static_holds_the_prior_and_the_estimate_of_every_lidar(review, rig, result):
    (tfs,) = by_topic(read(review))["/tf_static"]
    got = {t.child_frame_id: t for t in tfs.transforms}
    assert {t.parent_frame_id for t in tfs.transforms} == {rig.base_frame}
    assert set(got) == {s.frame_id for s in rig.sensors} | {"lidar_top_prior", "lidar_rear_prior"}
    doc = json.loads(result.model_dump_json())  # compare with the JSON a user has, not the objects
    for lr in doc["lidars"]:
        frame = rig.sensor(lr["lidar_id"]).frame_id
        np.testing.assert_allclose(_matrix(got[frame]), np.array(lr["rig_T_lidar"]), atol=1e-12)
        np.testing.assert_allclose(_matrix(got[f"{frame}_prior"]), np.array(lr["prior_rig_T_lidar"]), atol=1e-12)
        q = got[frame].rotation  # the named quaternion of the JSON, up to sign
        named = np.array([lr["rotation"][k] for k in ("qx", "qy", "qz", "qw")])
        xyzw = np.array([q.x, q.y, q.z, q.w])
        assert min(np.abs(named - xyzw).max(), np.abs(named + xyzw).max()) < 1e-12
    for c in rig.cameras:
        np.testing.assert_allclose(_matrix(got[c.frame_id]), rig.base_T(c.id), atol=1e-12)
    assert not np.allclose(_matrix(got["lidar_top"]), _matrix(got["lidar_top_prior"]), atol=1e-3)


def _independent_uv(rig: Rig, cam_id: str, cam_T_lidar: np.ndarray, xyz: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (centres at integers) and depths of the points in view, by the OpenCV models written out."""
    intr = rig.sensor(cam_id).intrinsics
    p = xyz.astype(np.float64) @ cam_T_lidar[:3, :3].T + cam_T_lidar[:3, 3]
    front = p[:, 2] > 1e-3
    p, z = p[front], p[front, 2]
    x, y = p[:, 0] / z, p[:, 1] / z
    D = intr.D
    if intr.distortion_model == "plumb_bob" and any(D):
        k1, k2, p1, p2, k3 = D
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        x, y = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    elif intr.distortion_model == "equidistant":
        k1, k2, k3, k4 = D
        r = np.hypot(x, y)
        th = np.arctan(r)
        thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
        s = np.where(r > 1e-12, thd / np.maximum(r, 1e-12), 1.0)
        x, y = x * s, y * s
    u, v = intr.fx * x + intr.cx, intr.fy * y + intr.cy
    ok = (np.round(u) >= 0) & (np.round(u) < intr.width) & (np.round(v) >= 0) & (np.round(v) < intr.height)
    return np.c_[u, v][ok], z[ok]


def assert_same_points(got: np.ndarray, want: np.ndarray) -> None:
    """The same set of points, each within the 1/16 px rounding (per axis) of its match, matched one to one."""
    from scipy.spatial import cKDTree

    assert got.shape == want.shape and len(got) > 0
    dist, idx = cKDTree(want).query(got)
    assert dist.max() <= math.sqrt(2) / 32 + 1e-9 and len(set(idx.tolist())) == len(got)
    np.testing.assert_allclose(got, want[idx], atol=1 / 32 + 1e-9)


def test_annotation_points_are_where_an_independent_projection_puts_them(review, rig, frames, result):
    msgs = by_topic(read(review))
    checked = 0
    for lr in result.lidars:
        poses = {"prior": np.array(lr.prior_rig_T_lidar), "estimate": np.array(lr.rig_T_lidar)}
        for c in rig.cameras:
            for pose, T in poses.items():
                anns = msgs[annotation_topic(c.id, lr.lidar_id, pose)]
                assert len(anns) == len(frames)
                for f, ann in zip(frames, anns, strict=True):
                    assert _ns(ann.timestamp) == f.images[c.id].stamp_ns
                    uv, depth = _independent_uv(rig, c.id, se3_inverse(rig.base_T(c.id)) @ T,
                                                f.clouds[lr.lidar_id].xyz)
                    pts = np.array([(p.x, p.y) for pa in ann.points for p in pa.points]).reshape(-1, 2)
                    assert len(pts) == len(uv)
                    # Foxglove's origin is the top-left pixel's corner: +0.5; coordinates are rounded to 1/16 px
                    assert_same_points(pts, uv + 0.5)
                    meta = {kv.key: kv.value for kv in ann.metadata}
                    assert meta == {"lidar": lr.lidar_id, "camera": c.id, "pose": pose,
                                    "points_in_view": str(len(uv)), "points_drawn": str(len(uv)),
                                    "ego_motion": "none"}
                    assert ann.texts[0].text.startswith(f"{pose}: {lr.lidar_id} -> {c.id}, {len(uv):,} points")
                    _check_depth_colours(ann, uv, depth, pose)
                    checked += len(uv)
    assert checked > 10_000  # the comparison covered many points, distorted cameras included


def _check_depth_colours(ann, uv: np.ndarray, depth: np.ndarray, pose: str) -> None:
    """Each PointsAnnotation is one depth bin of 2.5 m (16 over 40 m), farthest first, in its pose's colour map."""
    step = 40.0 / 16
    depths: dict[tuple[int, int], list[float]] = {}
    for (u, v), z in zip(np.round((uv + 0.5) * 16).astype(int), depth, strict=True):
        depths.setdefault((u, v), []).append(z)
    bins = []
    for pa in ann.points:
        assert pa.type == pa.POINTS and pa.thickness == 3.0  # 2 * point_radius + 1 at 160x120
        zs = [depths[(round(p.x * 16), round(p.y * 16))] for p in pa.points]
        k = min(int(z[0] / step) for z in zs)
        k = min(k, 15)
        assert all(any(min(int(zz / step), 15) == k for zz in z) for z in zs)
        want = depth_colours(np.array([(k + 0.5) * step]), 40.0, COLOUR_MAPS[pose])[0] / 255.0
        np.testing.assert_allclose([pa.outline_color.r, pa.outline_color.g, pa.outline_color.b], want, atol=1e-12)
        bins.append(k)
    assert bins == sorted(bins, reverse=True) and len(set(bins)) == len(bins)


def test_prior_and_estimate_colours_differ_and_the_estimate_uses_the_overlay_colours():
    centres = (np.arange(16) + 0.5) * 2.5
    est = {tuple(c) for c in depth_colours(centres, 40.0, COLOUR_MAPS["estimate"])}
    prior = {tuple(c) for c in depth_colours(centres, 40.0, COLOUR_MAPS["prior"])}
    assert est == {tuple(c) for c in depth_colours(centres, 40.0)} and not est & prior


def test_camera_calibrations_carry_the_rigs_camera_models(review, rig):
    msgs = by_topic(read(review))
    names = {"none": "plumb_bob", "plumb_bob": "plumb_bob", "equidistant": "kannala_brandt"}
    for c in rig.cameras:
        intr = c.intrinsics
        for cal in msgs[calibration_topic(c.id)]:
            assert cal.frame_id == c.frame_id and (cal.width, cal.height) == (intr.width, intr.height)
            np.testing.assert_allclose(np.array(cal.K).reshape(3, 3), intr.K)
            np.testing.assert_allclose(np.array(cal.P).reshape(3, 4), np.c_[intr.K, np.zeros(3)])
            assert cal.distortion_model == names[intr.distortion_model]
            assert list(cal.D) == (list(intr.D) if intr.is_distorted else [0.0] * 5)
        img = msgs[image_topic(c.id)][0]
        assert img.format == "jpeg" and img.frame_id == c.frame_id
        assert cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR).shape == (intr.height, intr.width, 3)
    # the repo's own rig drafter reads the cameras back, distortion models included, and the LiDAR at its estimate
    drafted = draft_rig_from_log(review)
    for c in rig.cameras:
        d = drafted.sensor(c.id).intrinsics
        assert d.distortion_model == c.intrinsics.distortion_model and np.allclose(d.D, c.intrinsics.D[:len(d.D)])


def test_clouds_are_the_sweeps_in_the_lidar_frames(review, rig, frames):
    msgs = by_topic(read(review))
    for lid in ("lidar_top", "lidar_rear"):
        for f, pc in zip(frames, msgs[cloud_topic(lid)], strict=True):
            assert pc.frame_id == rig.sensor(lid).frame_id and pc.point_stride == 16
            assert [(x.name, x.offset, x.type) for x in pc.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                       ("intensity", 12, 7)]
            np.testing.assert_array_equal(np.frombuffer(pc.data, "<f4").reshape(-1, 4), f.clouds[lid].points)


def test_bounds_frames_points_and_annotation_points(tmp_path, rig, frames, result):
    opts = ReviewOptions(max_frames=2, max_points=500, max_annotation_points=40)
    s = write_review_log(tmp_path / "r.mcap", rig, frames, result, opts)
    assert s.frames == [frames[0].timestamp_ns, frames[-1].timestamp_ns]  # spread: first and last
    msgs = by_topic(read(tmp_path / "r.mcap"))
    assert all(len(v) == 2 for t, v in msgs.items() if t != "/tf_static")
    assert all(len(pc.data) == 500 * 16 for pc in msgs[cloud_topic("lidar_top")])
    for ann in msgs[annotation_topic("cam_front", "lidar_top", "estimate")]:
        meta = {kv.key: kv.value for kv in ann.metadata}
        assert sum(len(pa.points) for pa in ann.points) == int(meta["points_drawn"]) == 40
        assert int(meta["points_in_view"]) > 40
    assert s.bytes == (tmp_path / "r.mcap").stat().st_size and s.messages["/tf_static"] == 1


def test_wide_cameras_are_reduced_as_the_engine_works(tmp_path, rigs_dir):
    rig = Rig.parse(small_rig(rigs_dir, 2560, 1440, n_cameras=1).to_dict())
    frames = make_frames(rig, 2, seed=1, n_points=3000)
    T = _moved(rig.base_T("lidar_top"), 1.0, 0.02)
    write_review_log(tmp_path / "r.mcap", rig, frames, make_result(rig, {"lidar_top": T}, frames))
    msgs = by_topic(read(tmp_path / "r.mcap"))
    img = cv2.imdecode(np.frombuffer(msgs[image_topic("cam_front")][0].data, np.uint8), cv2.IMREAD_COLOR)
    cal = msgs[calibration_topic("cam_front")][0]
    assert img.shape == (720, 1280, 3) and (cal.width, cal.height) == (1280, 720)
    K = rig.sensor("cam_front").intrinsics.K
    assert cal.K[0] == pytest.approx(K[0, 0] / 2) and cal.K[2] == pytest.approx((K[0, 2] + 0.5) / 2 - 0.5)
    ann = msgs[annotation_topic("cam_front", "lidar_top", "estimate")][0]
    pts = np.array([(p.x, p.y) for pa in ann.points for p in pa.points])
    assert len(pts) and pts[:, 0].max() <= 1280 and pts[:, 1].max() <= 720


def test_ego_motion_of_a_frame_moves_the_projection(tmp_path, rigs_dir):
    """A frame that carries the rig's motion to a camera's capture projects from where the rig then was."""
    rig = small_rig(rigs_dir, 160, 120, n_cameras=1)
    (f,) = make_frames(rig, 1, seed=2, n_points=4000)
    motion = np.eye(4)
    motion[0, 3] = -0.5  # the rig moved 0.5 m forward between the sweep and the image
    f.meta["base_motion"] = {"cam_front": motion.tolist()}
    res = make_result(rig, {"lidar_top": rig.base_T("lidar_top")}, [f])
    write_review_log(tmp_path / "r.mcap", rig, [f], res)
    ann = by_topic(read(tmp_path / "r.mcap"))[annotation_topic("cam_front", "lidar_top", "estimate")][0]
    assert {kv.key: kv.value for kv in ann.metadata}["ego_motion"] == "odometry"
    uv, _ = _independent_uv(rig, "cam_front", se3_inverse(rig.base_T("cam_front")) @ motion @ rig.base_T("lidar_top"),
                            f.clouds["lidar_top"].xyz)
    assert_same_points(np.array([(p.x, p.y) for pa in ann.points for p in pa.points]), uv + 0.5)


def test_the_log_path_gives_the_same_review_as_the_frames_in_memory(tmp_path, rig, frames, result, review):
    """`calibbev export --format mcap` (frames found again in the log) and the engine's artifact (frames in memory)
    write the same messages (png images: the log keeps the pixels)."""
    log = write_log(tmp_path / "drive.mcap", rig, frames, image_format="png")
    from calibbev.data.mcap_frames import McapFrameSource

    again = list(McapFrameSource(log, rig))
    res = result.model_copy(update={"frames": [FrameRef.of(f) for f in again]})
    assert all(r.log_time_ns is not None for r in res.frames)
    s = export_review_log(res, log, tmp_path / "exported.mcap", rig, ReviewOptions(max_annotation_points=100_000))
    assert s.warnings == [] and s.frames == [f.timestamp_ns for f in frames]
    a, b = read(review), read(tmp_path / "exported.mcap")
    assert [(t, s_, lt) for t, s_, lt, _ in a] == [(t, s_, lt) for t, s_, lt, _ in b]
    for (topic, _, _, x), (_, _, _, y) in zip(a, b, strict=True):
        if "projected" in topic or topic in ("/tf_static",) or topic.endswith(("/points", "/camera_info")):
            assert x.SerializeToString() == y.SerializeToString(), topic  # two files: two decoded classes


def test_a_result_without_frames_gets_frames_spread_over_the_log(tmp_path, rig, frames, result):
    log = write_log(tmp_path / "drive.mcap", rig, frames, image_format="jpeg")
    old = result.model_copy(update={"frames": []})
    s = export_review_log(old, log, tmp_path / "r.mcap", rig, ReviewOptions(max_frames=3))
    assert len(s.frames) == 3 and "lists no frames" in s.warnings[0]
    assert set(s.frames) <= {f.timestamp_ns for f in frames}


def test_points_field_is_the_protobuf_encoding():
    from foxglove_schemas_protobuf.Point2_pb2 import Point2
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation

    xy = np.array([[1.5, 2.25], [-3.0, 1e6], [0.0625, 7.0]])
    want = PointsAnnotation(points=[Point2(x=x, y=y) for x, y in xy]).SerializeToString()
    assert _points_field(xy) == want
    with_zero = PointsAnnotation()
    with_zero.MergeFromString(_points_field(np.array([[0.0, 4.0], [3.0, 0.0]])))
    assert [(p.x, p.y) for p in with_zero.points] == [(0.0, 4.0), (3.0, 0.0)]


def test_distort_points_inverts_undistort_and_refuses_folded_points(rig):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.6, 0.6, (200, 2))
    for cid in ("cam_front_left", "cam_front_right"):  # plumb_bob, equidistant
        intr = rig.sensor(cid).intrinsics
        uv, valid = distort_points(xy, intr)
        assert valid.all()
        if intr.distortion_model == "equidistant":
            back = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), intr.K, np.array(intr.D)).reshape(-1, 2)
        else:
            back = cv2.undistortPoints(uv.reshape(-1, 1, 2), intr.K, np.array(intr.D)).reshape(-1, 2)
        np.testing.assert_allclose(back, xy, atol=1e-6)
    # a strong barrel folds far points back into the image: they are not mapped
    strong = rig.sensor("cam_front_left").intrinsics.model_copy(update={"D": [-0.45, 0.0, 0.0, 0.0, 0.0]})
    far = np.array([[1.5, 0.0], [0.1, 0.05]])
    naive, _ = cv2.projectPoints(np.c_[far, np.ones(2)].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), strong.K,
                                 np.array(strong.D))
    assert 0 <= naive[0, 0, 0] < strong.width  # the fold: 56 deg off the axis, "inside" the image
    _, valid = distort_points(far, strong)
    assert valid.tolist() == [False, True]
    T = np.eye(4)
    uv, _, idx = project_to_image(strong, T, np.c_[far, np.ones(2)])
    assert idx.tolist() == [1]


def test_the_committed_layout_is_the_generated_one_and_names_the_review_topics(rigs_dir, tmp_path):
    rig = Rig.load(rigs_dir / "synthetic_surround6.json")
    committed = json.loads((REPO / "docs" / "foxglove_layout.json").read_text())
    assert committed == foxglove_layout(rig), "stale: regenerate docs/foxglove_layout.json (docs/FOXGLOVE.md)"
    configs = committed["configById"]

    def leaves(node) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(committed["layout"])) == sorted(configs)  # every panel placed once
    images = [v["imageMode"] for k, v in configs.items() if k.startswith("Image!")]
    assert [m["imageTopic"] for m in images] == [image_topic(c.id) for c in rig.cameras]
    small = small_rig(rigs_dir, 64, 48)  # the same sensor ids: the same topics
    frames = make_frames(small, 1, n_points=500)
    write_review_log(tmp_path / "r.mcap", small, frames,
                     make_result(small, {"lidar_top": small.base_T("lidar_top")}, frames))
    topics = {t for t, _, _, _ in read(tmp_path / "r.mcap")}
    named = {m["imageTopic"] for m in images} | {m["calibrationTopic"] for m in images}
    named |= {t for m in images for t in m["annotations"]} | set(configs["3D!review"]["topics"])
    assert named <= topics
    assert all(m["annotations"][annotation_topic(m["imageTopic"].split("/")[1], "lidar_top", "estimate")]["visible"]
               for m in images)


# -- broken inputs ----------------------------------------------------------------------------------------------------


def _no_output(folder: Path, name: str = "r.mcap") -> None:
    assert not (folder / name).exists()
    assert not [p.name for p in folder.iterdir() if p.name.startswith(f".{name}")], "a temporary file was left"


@pytest.fixture()
def logged(tmp_path, rig, frames, result):
    log = write_log(tmp_path / "drive.mcap", rig, frames, image_format="jpeg")
    from calibbev.data.mcap_frames import McapFrameSource

    res = result.model_copy(update={"frames": [FrameRef.of(f) for f in McapFrameSource(log, rig)]})
    (tmp_path / "result.json").write_text(res.model_dump_json())
    rig.save(tmp_path / "rig.json")
    out = tmp_path / "out"
    out.mkdir()
    return tmp_path, log, res, out


@pytest.mark.parametrize("text, match", [
    ("{", "not a calibration result"),
    ('{"rig_name": "x"}', "not a calibration result"),
    ("[1, 2]", "not a calibration result"),
    ("", "not a calibration result"),
])
def test_a_broken_result_file(logged, rig, text, match):
    tmp, log, _, out = logged
    (tmp / "bad.json").write_text(text)
    with pytest.raises(BadInputError, match=match):
        export_review_log(tmp / "bad.json", log, out / "r.mcap", rig)
    with pytest.raises(NotFoundError, match="result file not found"):
        load_result(tmp / "absent.json")
    _no_output(out)


@pytest.mark.parametrize("content", [b"", b"not an mcap at all\n" * 10, b"#ROSBAG V2.0\n" + b"\0" * 100])
def test_a_log_that_is_not_mcap(logged, rig, content):
    tmp, _, res, out = logged
    (tmp / "bad.mcap").write_bytes(content)
    with pytest.raises(CorruptFileError):
        export_review_log(res, tmp / "bad.mcap", out / "r.mcap", rig)
    _no_output(out)


def test_a_truncated_log(logged, rig, frames):
    tmp, log, res, out = logged
    raw = log.read_bytes()
    for cut, match in ((20, "truncated"), (len(raw) // 2, "no message could be read")):  # one chunk: all lost
        (tmp / "cut.mcap").write_bytes(raw[:cut])
        with pytest.raises(CorruptFileError, match=match):
            export_review_log(res, tmp / "cut.mcap", out / "r.mcap", rig)
        _no_output(out)
    small = write_log(tmp / "chunked.mcap", rig, frames, image_format="jpeg", chunk_size=32 * 1024).read_bytes()
    (tmp / "half.mcap").write_bytes(small[: len(small) // 2])  # the frames before the cut are salvaged
    with pytest.warns(UserWarning, match="salvaged"):
        s = export_review_log(res, tmp / "half.mcap", out / "r.mcap", rig)
    assert 0 < len(s.frames) < N_FRAMES and "not in" in s.warnings[0]
    assert len(by_topic(read(out / "r.mcap"))[cloud_topic("lidar_top")]) == len(s.frames)


def test_a_log_without_the_results_frames(logged, rig, frames):
    tmp, _, res, out = logged
    later = 10**12  # the same scene, 1000 s later: another drive
    other = [Frame(f.timestamp_ns + later,
                   {c: CameraImage(im.image, im.stamp_ns + later) for c, im in f.images.items()},
                   {lid: LidarSweep(sw.points, sw.stamp_ns + later) for lid, sw in f.clouds.items()}, index=f.index)
             for f in frames]
    log = write_log(tmp / "other.mcap", rig, other, image_format="jpeg")
    with pytest.raises(InsufficientDataError, match="is it the log the calibration read"):
        export_review_log(res, log, out / "r.mcap", rig)
    _no_output(out)


def test_a_result_of_another_rig(logged, rig, frames):
    _, log, res, out = logged
    cases = [
        (res.model_copy(update={"rig_name": "van-007"}), rig, BadInputError, "the result is for rig 'van-007'"),
        (res.model_copy(update={"lidars": [res.lidars[0].model_copy(update={"lidar_id": "lidar_nose"})]}), rig,
         NotFoundError, "LiDAR 'lidar_nose'"),
        (res, rig.with_sensor_pose("lidar_top", _moved(rig.base_T("lidar_top"), 0.5, 0.0), "prior"), BadInputError,
         "prior of 'lidar_top' is 0.5"),
        (res, rig.with_sensor_pose("cam_back", _moved(rig.base_T("cam_back"), 0.2, 0.0), "prior"), BadInputError,
         "camera 'cam_back' of the result is not where"),
    ]
    for r, other_rig, exc, match in cases:
        with pytest.raises(exc, match=match):
            export_review_log(r, log, out / "r.mcap", other_rig)
        with pytest.raises(exc, match=match):  # the frames in memory are checked the same way
            write_review_log(out / "r.mcap", other_rig, frames, r)
        _no_output(out)


def test_a_failure_while_writing_leaves_the_previous_file_and_no_temporary(tmp_path, rig, frames, result,
                                                                            monkeypatch):
    out = tmp_path / "r.mcap"
    out.write_bytes(b"the previous review")
    import calibbev.review_log as rl

    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        if len(calls) > 5:
            raise OSError("disk full")
        return real(*args, **kwargs)

    real = rl.annotation_message
    monkeypatch.setattr(rl, "annotation_message", boom)
    with pytest.raises(OSError, match="disk full"):
        write_review_log(out, rig, frames, result)
    assert out.read_bytes() == b"the previous review"
    assert [p.name for p in tmp_path.iterdir()] == ["r.mcap"]
    bad = [Frame(f.timestamp_ns, {"cam_front": CameraImage(np.zeros((10, 10, 3), np.uint8), f.timestamp_ns)},
                 {"lidar_top": LidarSweep(np.zeros((1, 4), np.float32), f.timestamp_ns)}, index=f.index)
           for f in frames[:1]]
    with pytest.raises(BadInputError, match="the rig says 160x120"):
        write_review_log(tmp_path / "s.mcap", rig, bad, result)
    with pytest.raises(InsufficientDataError, match="no frame with a camera image"):
        write_review_log(tmp_path / "s.mcap", rig, [Frame(1, {}, frames[0].clouds)], result)
    _no_output(tmp_path, "s.mcap")


def test_the_cli(logged, capsys):
    from calibbev.cli import main

    tmp, log, _, out = logged
    args = ["export", "--result", str(tmp / "result.json"), "--log", str(log), "--format", "mcap"]
    assert main([*args, "--out", str(out / "r.mcap"), "--rig", str(tmp / "rig.json"), "--layout",
                 str(out / "layout.json"), "--max-frames", "3"]) == 0
    printed = capsys.readouterr().out
    assert "review log:" in printed and "3 frames" in printed
    assert len(by_topic(read(out / "r.mcap"))[cloud_topic("lidar_top")]) == 3
    assert json.loads((out / "layout.json").read_text()) == foxglove_layout(Rig.load(tmp / "rig.json"),
                                                                           ["lidar_top", "lidar_rear"])
    assert main([*args]) == 2 and "needs --log" in capsys.readouterr().err
    (tmp / "bad.json").write_text("{")
    assert main(["export", "--result", str(tmp / "bad.json"), "--log", str(log), "--format", "mcap", "--out",
                 str(out / "x.mcap"), "--rig", str(tmp / "rig.json")]) == 2
    assert "not a calibration result" in capsys.readouterr().err and not (out / "x.mcap").exists()
    # without --rig, the log's rig: the simulated log embeds the same rig here
    assert main([*args, "--out", str(out / "y.mcap")]) == 0
    (a,), (b,) = by_topic(read(out / "y.mcap"))["/tf_static"], by_topic(read(out / "r.mcap"))["/tf_static"]
    assert a.SerializeToString() == b.SerializeToString()
