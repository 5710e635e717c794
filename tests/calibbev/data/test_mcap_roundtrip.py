"""Write -> inventory -> read -> frames round trips for every encoding, plus the rig a log carries."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.data.frame import FrameSource
from calibbev.data.mcap_frames import McapFrameSource, SyncOptions, iter_frames
from calibbev.data.mcap_log import open_log, read_rig_metadata
from calibbev.data.mcap_rig import draft_rig_from_log
from calibbev.data.mcap_write import ENCODINGS, RIG_METADATA_NAME, McapLogWriter, write_log
from calibbev.errors import BadInputError
from calibbev.geometry import make_se3, quat_to_matrix
from calibbev.rig import Rig
from tests.calibbev.data.mcap_testlib import T0, make_frames, rewrite, small_rig, strip_summary

N_FRAMES = 4


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return small_rig(rigs_dir)


@pytest.fixture(scope="module")
def frames(rig):
    return make_frames(rig, N_FRAMES, seed=3)


def _assert_frames_equal(got, want, exact_images: bool) -> None:
    assert [f.timestamp_ns for f in got] == [f.timestamp_ns for f in want]
    for g, w in zip(got, want, strict=True):
        assert set(g.images) == set(w.images)
        assert set(g.clouds) == set(w.clouds)
        for cid, img in w.images.items():
            assert g.images[cid].stamp_ns == img.stamp_ns
            if exact_images:
                np.testing.assert_array_equal(g.images[cid].image, img.image)
            else:  # lossless png is exact as well; jpeg of random noise is only roughly equal
                diff = np.abs(g.images[cid].image.astype(int) - img.image.astype(int))
                assert diff.mean() < 40
        for lid, sweep in w.clouds.items():
            assert g.clouds[lid].stamp_ns == sweep.stamp_ns
            np.testing.assert_array_equal(g.clouds[lid].points, sweep.points)  # float32 written as float32


def _assert_rigs_equal(a: Rig, b: Rig) -> None:
    assert a.base_frame == b.base_frame
    assert sorted(a.sensor_ids) == sorted(b.sensor_ids)
    for s in b.sensors:
        d = a.sensor(s.id)
        assert d.type == s.type and d.frame_id == s.frame_id
        np.testing.assert_allclose(a.T(s.id, a.base_frame), b.T(s.id, b.base_frame), atol=1e-6)
        if s.intrinsics is not None:
            assert d.intrinsics is not None
            np.testing.assert_allclose(d.intrinsics.K, s.intrinsics.K, atol=1e-9)
            assert (d.intrinsics.width, d.intrinsics.height) == (s.intrinsics.width, s.intrinsics.height)
            assert d.intrinsics.distortion_model == s.intrinsics.distortion_model
            np.testing.assert_allclose(d.intrinsics.D, s.intrinsics.D)


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("image_format", ["raw", "png"])
def test_round_trip_every_encoding(tmp_path, rig, frames, encoding, image_format):
    path = write_log(tmp_path / "log.mcap", rig, frames, encoding=encoding, image_format=image_format)
    log = open_log(path)
    inv = log.inventory()
    assert inv.summary_present and inv.complete
    n_cams = len(rig.cameras)
    by_topic = {t.name: t for t in inv.topics}
    for c in rig.cameras:
        assert by_topic[c.topic].count == N_FRAMES
        assert by_topic[c.topic].kind == "image"
        assert by_topic[c.camera_info_topic].count == N_FRAMES
    assert by_topic["/lidar_top/points"].count == N_FRAMES
    assert by_topic["/tf_static"].count == 1
    assert inv.message_count == N_FRAMES * (2 * n_cams + 1) + 1
    assert inv.start_ns == T0
    assert inv.end_ns == frames[-1].timestamp_ns + (n_cams - 1) * 1_000_000
    assert RIG_METADATA_NAME in inv.metadata
    want_enc = {"ros2": "cdr", "foxglove-protobuf": "protobuf", "foxglove-json": "json"}[encoding]
    assert {t.message_encoding for t in inv.topics} == {want_enc}

    got = list(iter_frames(log, rig))
    _assert_frames_equal(got, frames, exact_images=True)  # raw and png are lossless
    rep = log.sync_report
    assert rep.frames_synced == N_FRAMES and rep.sweeps_skipped == 0 and rep.complete
    assert set(rep.sensors_matched) == set(rig.sensor_ids)
    assert all(m["by"] == "topic" for m in rep.sensors_matched.values())
    assert got[0].gt_rig == rig  # the embedded rig is attached as ground truth

    _assert_rigs_equal(draft_rig_from_log(path), rig)
    assert read_rig_metadata(path) == rig


def test_jpeg_round_trip_is_close(tmp_path, rig):
    # smooth images survive jpeg nearly unchanged; random noise would not
    frames = make_frames(rig, 2, seed=1)
    yy, xx = np.mgrid[0:rig.cameras[0].intrinsics.height, 0:rig.cameras[0].intrinsics.width]
    smooth = np.stack([xx * 3, yy * 4, (xx + yy) * 2], -1).astype(np.uint8)
    for f in frames:
        for img in f.images.values():
            img.image[:] = smooth
    path = write_log(tmp_path / "j.mcap", rig, frames, image_format="jpeg")
    got = list(iter_frames(open_log(path), rig))
    assert len(got) == 2
    for g in got:
        for img in g.images.values():
            assert np.abs(img.image.astype(int) - smooth.astype(int)).mean() < 3


def test_gt_rig_differs_from_written_rig(tmp_path, rig, frames):
    prior = rig.with_sensor_pose("lidar_top", rig.base_T("lidar_top") @ make_se3(np.eye(3), np.array([0.1, 0, 0])),
                                 "prior")
    path = write_log(tmp_path / "p.mcap", prior, frames, gt_rig=rig)
    assert read_rig_metadata(path) == rig
    drafted = draft_rig_from_log(path)
    np.testing.assert_allclose(drafted.base_T("lidar_top"), prior.base_T("lidar_top"), atol=1e-9)
    write_log(tmp_path / "n.mcap", rig, frames, embed_rig=False)
    assert read_rig_metadata(tmp_path / "n.mcap") is None


@pytest.mark.parametrize("variant", ["stripped", "no_summary_unchunked", "summary_unchunked", "lz4"])
def test_no_summary_and_unchunked_give_the_same_inventory_and_frames(tmp_path, rig, frames, variant):
    src = write_log(tmp_path / "src.mcap", rig, frames)
    dst = tmp_path / "dst.mcap"
    if variant == "stripped":
        strip_summary(src, dst)
    elif variant == "no_summary_unchunked":
        rewrite(src, dst, summary=False, chunked=False)
    elif variant == "summary_unchunked":
        rewrite(src, dst, summary=True, chunked=False)
    else:
        rewrite(src, dst, compression="lz4", chunk_size=20_000)
    a, b = open_log(src).inventory(), open_log(dst).inventory()
    assert b.summary_present == (variant in ("summary_unchunked", "lz4"))
    if not b.summary_present:
        assert open_log(dst).summary is None
    assert [t.to_dict() for t in a.topics] == [t.to_dict() for t in b.topics]
    assert (a.start_ns, a.end_ns, a.message_count) == (b.start_ns, b.end_ns, b.message_count)
    assert b.metadata == [RIG_METADATA_NAME] and b.complete
    log = open_log(dst)
    _assert_frames_equal(list(iter_frames(log, rig)), frames, exact_images=True)
    assert log.sync_report.warnings == []
    assert log.embedded_rig() == rig
    _assert_rigs_equal(draft_rig_from_log(dst), rig)


def test_frame_source_protocol_and_repeat_iteration(tmp_path, rig, frames):
    path = write_log(tmp_path / "fs.mcap", rig, frames, encoding="foxglove-protobuf")
    src = McapFrameSource(path)  # rig from the embedded metadata
    assert isinstance(src, FrameSource)
    assert src.rig == rig
    assert len(list(src)) == N_FRAMES
    assert len(list(src)) == N_FRAMES
    assert src.sync_report.frames_synced == N_FRAMES
    src2 = McapFrameSource(write_log(tmp_path / "fs2.mcap", rig, frames, embed_rig=False))  # drafted
    _assert_rigs_equal(src2.rig, rig)
    assert len(list(src2)) == N_FRAMES


def test_time_window_and_max_frames(tmp_path, rig, frames):
    path = write_log(tmp_path / "w.mcap", rig, frames)
    log = open_log(path)
    got = list(iter_frames(log, rig, SyncOptions(start_ns=frames[1].timestamp_ns, end_ns=frames[3].timestamp_ns)))
    assert [f.timestamp_ns for f in got] == [frames[1].timestamp_ns, frames[2].timestamp_ns]
    got = list(iter_frames(log, rig, SyncOptions(max_frames=3)))
    assert len(got) == 3 and log.sync_report.stopped == "max_frames"
    assert [f.index for f in got] == [0, 1, 2]
    assert list(iter_frames(log, rig, SyncOptions(max_frames=0))) == []


def test_topicless_rig_matches_by_frame_id(tmp_path, rig, frames):
    d = rig.to_dict()
    for s in d["sensors"]:
        s.pop("topic", None)
        s.pop("camera_info_topic", None)
    bare = Rig.parse(d)
    path = write_log(tmp_path / "d.mcap", bare, frames)  # default topics /<id>/image, /<id>/points
    log = open_log(path)
    assert "/cam_front/image" in {t.name for t in log.inventory().topics}
    renamed = Rig.parse({**d, "sensors": [{**s, "topic": f"/elsewhere/{s['id']}"} for s in d["sensors"]]})
    got = list(iter_frames(log, renamed))
    _assert_frames_equal(got, frames, exact_images=True)
    assert all(m["by"] == "frame_id" for m in log.sync_report.sensors_matched.values())
    assert log.sync_report.sensors_matched["cam_front"]["topic"] == "/cam_front/image"


def test_writer_rejects_bad_input(tmp_path, rig, frames):
    with pytest.raises(BadInputError, match="encoding"):
        McapLogWriter(tmp_path / "x.mcap", rig, encoding="ros3")  # type: ignore[arg-type]
    with pytest.raises(BadInputError, match="image_format"):
        McapLogWriter(tmp_path / "x.mcap", rig, image_format="gif")  # type: ignore[arg-type]
    small = small_rig_with_two_cameras(rig)
    with McapLogWriter(tmp_path / "y.mcap", small) as w, pytest.raises(BadInputError, match="not a camera"):
        w.write_frame(frames[0])  # frames carry six cameras


def small_rig_with_two_cameras(rig: Rig) -> Rig:
    d = rig.to_dict()
    d["sensors"] = [s for s in d["sensors"] if s["type"] == "lidar" or s["id"] in ("cam_front", "cam_back")]
    return Rig.parse(d)


def test_tf_static_carries_rig_transforms_with_intermediate_frames(tmp_path, rig, frames):
    # a rig with a mount frame between base and the front camera survives the round trip through /tf_static
    d = rig.to_dict()
    mount_T = make_se3(quat_to_matrix(np.array([0.9, 0.1, -0.2, 0.3])), np.array([1.0, 0.2, 1.2]))
    from calibbev.rig import Extrinsic

    d["frames"] = [{"frame_id": "mount", "extrinsic": Extrinsic.from_matrix("base_link", mount_T).model_dump()}]
    cam = next(s for s in d["sensors"] if s["id"] == "cam_front")
    cam_base = rig.base_T("cam_front")
    cam["extrinsic"] = Extrinsic.from_matrix("mount", np.linalg.inv(mount_T) @ cam_base).model_dump(mode="json")
    nested = Rig.parse(d)
    np.testing.assert_allclose(nested.base_T("cam_front"), cam_base, atol=1e-12)
    for enc in ENCODINGS:
        path = write_log(tmp_path / f"n_{enc}.mcap", nested, frames[:1], encoding=enc, embed_rig=False)
        drafted = draft_rig_from_log(path)
        assert [f.frame_id for f in drafted.frames] == ["mount"]
        assert drafted.sensor("cam_front").extrinsic.parent == "mount"
        _assert_rigs_equal(drafted, nested)


def test_unrelated_unreadable_topic_is_ignored_but_a_rig_topic_is_refused(tmp_path, rig, frames):
    """An extra image topic in ros2idl (no decoder) does not stop the pass or the draft; on a rig topic it is an
    UnsupportedFormatError naming the topic."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from calibbev.errors import UnsupportedFormatError

    src = write_log(tmp_path / "a.mcap", rig, frames)
    dst = tmp_path / "b.mcap"
    with open(src, "rb") as f, open(dst, "wb") as out:
        r = make_reader(f)
        w = Writer(out)
        w.start("ros2", "test")
        for md in r.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        idl = w.register_channel("/thermal/image", "cdr", w.register_schema("sensor_msgs/msg/Image", "ros2idl", b"x"))
        sids, cids = {}, {}
        for schema, ch, msg in r.iter_messages(log_time_order=False):
            if schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in cids:
                cids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sids[schema.id])
            w.add_message(cids[ch.id], msg.log_time, msg.data, msg.publish_time)
            w.add_message(idl, msg.log_time, b"\0\1\0\0", msg.log_time)
        w.finish()
    log = open_log(dst)
    _assert_frames_equal(list(iter_frames(log, rig)), frames, exact_images=True)
    assert any("/thermal/image" in w and "ros2idl" in w for w in log.sync_report.warnings)
    drafted = draft_rig_from_log(log)
    _assert_rigs_equal(drafted, rig)
    assert any("/thermal/image" in n for n in drafted.metadata["draft_notes"])
    d = rig.to_dict()
    d["sensors"][0]["topic"] = "/thermal/image"
    with pytest.raises(UnsupportedFormatError, match=r"/thermal/image.*ros2idl"):
        list(iter_frames(log, Rig.parse(d)))


def test_broken_embedded_rig_is_a_clear_error_but_does_not_stop_frames(tmp_path, rig, frames):
    from calibbev.errors import CorruptFileError

    with McapLogWriter(tmp_path / "r.mcap", rig, embed_rig=False) as w:
        w.write_metadata(RIG_METADATA_NAME, {"rig": '{"name": "x", "sensors": []}'})
        for f in frames:
            w.write_frame(f)
    log = open_log(tmp_path / "r.mcap")
    with pytest.raises(CorruptFileError, match="embedded rig"):
        log.embedded_rig()
    got = list(iter_frames(log, rig))
    assert len(got) == N_FRAMES and got[0].gt_rig is None
    assert any("gt_rig left unset" in w for w in log.sync_report.warnings)
    with McapLogWriter(tmp_path / "s.mcap", rig) as w, pytest.raises(BadInputError, match="strings"):
        w.write_metadata("x", {"a": 1})  # type: ignore[dict-item]


def test_report_is_complete_when_the_consumer_stops_early(tmp_path, rig, frames):
    log = open_log(write_log(tmp_path / "e.mcap", rig, frames))
    for _ in iter_frames(log, rig):
        break
    rep = log.sync_report
    assert rep.frames_synced == 1 and set(rep.sensors_matched) == set(rig.sensor_ids)
    assert rep.sensors_unmatched == {}


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_ring_index_round_trip(tmp_path, rig, encoding):
    """A sweep's ring index is written as a uint16 ``ring`` field and read back into LidarSweep.ring, exactly, with
    the points; a sweep without one is written without it."""
    from calibbev.data.frame import Frame, LidarSweep

    frames = make_frames(rig, 3, seed=4)
    rings = []
    for k, f in enumerate(frames):
        sweep = f.clouds["lidar_top"]
        ring = (np.arange(len(sweep.points)) % 32).astype(np.uint16) if k != 1 else None
        rings.append(ring)
        frames[k] = Frame(f.timestamp_ns, f.images, {"lidar_top": LidarSweep(sweep.points, sweep.stamp_ns, ring)},
                          index=k)
    got = list(iter_frames(open_log(write_log(tmp_path / f"r_{encoding}.mcap", rig, frames, encoding=encoding)),
                           rig))
    assert len(got) == 3
    for g, f, ring in zip(got, frames, rings, strict=True):
        np.testing.assert_array_equal(g.clouds["lidar_top"].points, f.clouds["lidar_top"].points)
        if ring is None:
            assert g.clouds["lidar_top"].ring is None
        else:
            np.testing.assert_array_equal(g.clouds["lidar_top"].ring, ring)


def test_an_embedded_rig_altered_in_place_is_caught_by_its_digest(tmp_path, rig, frames):
    """MCAP gives a metadata record no CRC: a digit of the embedded rig changed in the file still parses as a rig,
    but no longer matches the record's sha256, and reading it says so; a record written without a digest (older
    logs) is read as it is."""
    from calibbev.errors import CorruptFileError

    path = write_log(tmp_path / "d.mcap", rig, frames)
    assert read_rig_metadata(path) == rig and "sha256" in open_log(path).metadata()[RIG_METADATA_NAME]
    data = path.read_bytes()
    text = rig.to_json(indent=None).encode()
    at = data.index(text)
    i = at + text.index(b'"translation"') + text[text.index(b'"translation"'):].index(b"0")  # a digit of an extrinsic
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:i] + (b"1" if data[i:i + 1] != b"1" else b"2") + data[i + 1:])
    with pytest.raises(CorruptFileError, match="sha256"):
        read_rig_metadata(bad)
    with McapLogWriter(tmp_path / "old.mcap", rig, embed_rig=False) as w:
        w.write_metadata(RIG_METADATA_NAME, {"rig": rig.to_json(indent=None), "role": "ground_truth"})
        for f in frames:
            w.write_frame(f)
    assert read_rig_metadata(tmp_path / "old.mcap") == rig
