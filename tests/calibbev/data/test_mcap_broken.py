"""Broken and hostile files: missing, empty, not MCAP, truncated at several offsets, corrupted chunks and CRCs, and
sizes over the limits. Each either raises a CalibBEV error naming the problem or salvages with a warning that says how
many messages were read."""

from __future__ import annotations

import re
import struct
import warnings

import numpy as np
import pytest

from calibbev.data.frame import CameraImage, Frame, LidarSweep
from calibbev.data.mcap_decode import McapLimits
from calibbev.data.mcap_frames import SyncOptions, iter_frames
from calibbev.data.mcap_log import McapSalvageWarning, _PassState, open_log
from calibbev.data.mcap_write import write_log
from calibbev.errors import CorruptFileError, LimitExceededError, NotFoundError
from tests.calibbev.data.mcap_testlib import chunk_offsets, make_frames, small_rig, strip_summary

N_FRAMES = 6


@pytest.fixture(scope="module")
def rig(rigs_dir):
    return small_rig(rigs_dir, n_cameras=3)


@pytest.fixture(scope="module")
def good(tmp_path_factory, rig):
    """A healthy log with many small chunks (so damage can hit one chunk)."""
    path = tmp_path_factory.mktemp("good") / "good.mcap"
    frames = make_frames(rig, N_FRAMES, seed=7)
    write_log(path, rig, frames, chunk_size=12_000)
    return path, frames


def _read_all(path, rig, **opt):
    log = open_log(path)
    inv = log.inventory()
    frames = list(iter_frames(log, rig, SyncOptions(**opt)))
    return log, inv, frames


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(NotFoundError, match="not found"):
        open_log(tmp_path / "nope.mcap")
    with pytest.raises(Exception, match="directory"):
        open_log(tmp_path)


@pytest.mark.parametrize("content,match", [
    (b"", "empty file"),
    (b"\x89MC", "truncated"),
    (bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)), "not an MCAP file"),
    (b"#ROSBAG V2.0\n" + b"\0" * 100, "ROS 1 bag"),
    (b"\x89MCAP0\r\n", "truncated"),
])
def test_not_an_mcap(tmp_path, content, match):
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    with pytest.raises(CorruptFileError, match=match):
        open_log(p).inventory()


def test_truncated_inside_the_header(tmp_path, good):
    data = good[0].read_bytes()
    p = tmp_path / "h.mcap"
    p.write_bytes(data[:20])
    with pytest.raises(CorruptFileError, match="ends inside the MCAP header"):
        open_log(p).inventory()


def test_header_only_has_nothing_to_salvage(tmp_path, good, rig):
    data = good[0].read_bytes()
    first_chunk = chunk_offsets(good[0])[0][0]
    p = tmp_path / "h.mcap"
    p.write_bytes(data[:first_chunk])  # magic + header (+ metadata) and nothing else
    with pytest.raises(CorruptFileError, match="no message could be read"):
        open_log(p).inventory()
    with pytest.raises(CorruptFileError, match="no message could be read"):
        list(iter_frames(open_log(p), rig))


@pytest.mark.parametrize("where", ["mid_chunk_2", "mid_last_chunk", "missing_footer", "mid_summary"])
def test_truncated_files_are_salvaged_with_a_warning(tmp_path, good, rig, where):
    path, frames = good
    data = path.read_bytes()
    chunks = chunk_offsets(path)
    cut = {
        "mid_chunk_2": chunks[2][0] + chunks[2][1] // 2,
        "mid_last_chunk": chunks[-1][0] + 100,
        "missing_footer": len(data) - 20,
        "mid_summary": chunks[-1][0] + chunks[-1][1] + 200,
    }[where]
    p = tmp_path / "t.mcap"
    p.write_bytes(data[:cut])
    with pytest.warns(McapSalvageWarning, match=r"salvaged (\d+) messages") as rec:
        log, inv, got = _read_all(p, rig)
    assert not inv.summary_present and not inv.complete
    assert any("truncated" in str(w.message) for w in rec)
    n = int(re.search(r"salvaged (\d+) messages", str(rec[0].message)).group(1))
    assert n == inv.message_count > 0
    total = N_FRAMES * (2 * len(rig.cameras) + 1) + 1
    if where in ("missing_footer", "mid_summary"):  # all data is before the cut
        assert n == total and len(got) == N_FRAMES
    else:
        assert n < total and len(got) <= N_FRAMES
        if where == "mid_chunk_2":
            assert len(got) < N_FRAMES
    for g in got:  # what was salvaged is right
        want = frames[(g.timestamp_ns - frames[0].timestamp_ns) // 100_000_000]
        for c in rig.cameras:
            np.testing.assert_array_equal(g.images[c.id].image, want.images[c.id].image)
    rep = log.sync_report
    assert not rep.complete and rep.stopped == "corruption" and "salvaged" in rep.warnings[0]
    with pytest.raises(CorruptFileError, match="truncated"):
        list(iter_frames(open_log(p), rig, SyncOptions(strict=True)))


def _flip(data: bytes, offset: int) -> bytes:
    b = bytearray(data)
    b[offset] ^= 0xFF
    return bytes(b)


@pytest.mark.parametrize("damage", ["payload", "crc", "length"])
def test_corrupt_chunk_is_skipped_and_counted(tmp_path, good, rig, damage):
    path, _ = good
    data = path.read_bytes()
    start, length = chunk_offsets(path)[-3]  # after the chunks that define the channels
    if damage == "payload":
        bad = _flip(data, start + length // 2)
    elif damage == "crc":  # record header 9 + start/end time 16 + uncompressed size 8 -> the CRC
        bad = _flip(data, start + 9 + 16 + 8)
    else:  # the compressed-data length inside the chunk record, 1000 bytes short
        off = start + 9 + 16 + 8 + 4
        (n,) = struct.unpack_from("<I", data, off)
        off += 4 + n  # compression string
        b = bytearray(data)
        struct.pack_into("<Q", b, off, struct.unpack_from("<Q", data, off)[0] - 1000)
        bad = bytes(b)
    p = tmp_path / "c.mcap"
    p.write_bytes(bad)
    with pytest.warns(McapSalvageWarning, match="unreadable chunk"):
        log, inv, got = _read_all(p, rig)
    assert inv.summary_present  # the summary is intact: inventory needs no chunk
    assert 0 < len(got) < N_FRAMES
    assert "chunk at offset" in log.sync_report.warnings[0]
    assert not log.sync_report.complete
    with pytest.raises(CorruptFileError, match="chunk at offset"):
        list(iter_frames(open_log(p), rig, SyncOptions(strict=True)))
    if damage == "length":  # without the summary the record length keeps the stream aligned: chunk skipped too
        q = strip_summary(p, tmp_path / "cs.mcap")
        with pytest.warns(McapSalvageWarning, match="unreadable"):
            _, _, got2 = _read_all(q, rig)
        assert [f.timestamp_ns for f in got2] == [f.timestamp_ns for f in got]
    if damage == "crc":  # without CRC checks the (intact) payload reads fine
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert len(list(iter_frames(open_log(p, validate_crcs=False), rig))) == N_FRAMES


def test_corrupt_chunk_without_summary_is_skipped(tmp_path, good, rig):
    path, _ = good
    stripped = strip_summary(path, tmp_path / "s.mcap")
    start, length = chunk_offsets(path)[-3]  # a chunk after all channel records (those live in the first chunks)
    p = tmp_path / "sc.mcap"
    p.write_bytes(_flip(stripped.read_bytes(), start + length // 2))
    with pytest.warns(McapSalvageWarning, match="unreadable"):
        _, inv, got = _read_all(p, rig)
    assert not inv.summary_present and 0 < len(got) < N_FRAMES


def test_every_chunk_corrupt_raises(tmp_path, good, rig):
    path, _ = good
    data = path.read_bytes()
    for start, length in chunk_offsets(path):
        data = _flip(data, start + length // 2)
    p = tmp_path / "all.mcap"
    p.write_bytes(data)
    with pytest.raises(CorruptFileError, match="no message could be read"):
        list(iter_frames(open_log(p), rig))


@pytest.mark.parametrize("summary", [True, False])
def test_message_and_record_limits(tmp_path, good, rig, summary):
    path = good[0] if summary else strip_summary(good[0], tmp_path / "ns.mcap")
    with pytest.raises(LimitExceededError, match=r"message on /cam_\w+/image/compressed is \d+ bytes.*max_message"):
        list(iter_frames(open_log(path, McapLimits(max_message_bytes=5000)), rig))
    with pytest.raises(LimitExceededError, match="max_record_bytes"):
        list(iter_frames(open_log(path, McapLimits(max_record_bytes=8000)), rig))


def test_image_dimension_and_point_limits(tmp_path, rig, good):
    with pytest.raises(LimitExceededError, match=r"image on /cam_\w+/image/compressed is 64x48.*max_image_width"):
        list(iter_frames(open_log(good[0], McapLimits(max_image_width=32)), rig))
    with pytest.raises(LimitExceededError, match=r"point cloud on /lidar_top/points has 200 points.*max_points"):
        list(iter_frames(open_log(good[0], McapLimits(max_points=100)), rig))
    with pytest.raises(LimitExceededError, match="max_channels"):
        open_log(good[0], McapLimits(max_channels=3)).inventory()
    big = small_rig(rig_dir_of(), width=200, height=100, n_cameras=1)
    t = 1_000
    f = Frame(t, {big.cameras[0].id: CameraImage(np.zeros((100, 200, 3), np.uint8), t)},
              {"lidar_top": LidarSweep(np.ones((3, 4), np.float32), t)})
    for fmt in ("png", "jpeg"):  # compressed: refused from the header, before decoding
        p = write_log(tmp_path / f"big_{fmt}.mcap", big, [f], image_format=fmt)
        with pytest.raises(LimitExceededError, match="200x100"):
            list(iter_frames(open_log(p, McapLimits(max_image_height=64)), big))


def _many_channels_log(path, n_channels, n_schemas):
    """A chunked log whose summary indexes the chunks but does not repeat channels or schemas: they are declared only
    inside the chunks, so only the record loop of the indexed pass can count them."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=256, repeat_channels=False, repeat_schemas=False)
        w.start(profile="", library="calibbev-tests")
        schemas = [w.register_schema(f"test/Thing{k}", "jsonschema", b"{}") for k in range(n_schemas)]
        for k in range(n_channels):
            cid = w.register_channel(f"/thing_{k}", "json", schemas[k % n_schemas])
            w.add_message(cid, log_time=1_000 + k, data=b"{}", publish_time=1_000 + k)
        w.finish()
    return path


@pytest.mark.parametrize("what,limits", [("channels", McapLimits(max_channels=3)),
                                         ("schemas", McapLimits(max_schemas=3))])
def test_channels_and_schemas_declared_in_chunks_count_in_the_indexed_pass(tmp_path, what, limits):
    path = _many_channels_log(tmp_path / f"many_{what}.mcap", n_channels=5, n_schemas=5 if what == "schemas" else 1)
    s = open_log(path).summary
    assert s is not None and len(s.chunk_indexes) > 1  # the indexed pass reads this log ...
    assert not s.channels and not s.schemas  # ... and the summary's own counts pass the limits
    state = _PassState()
    assert len(list(open_log(path)._iter_records(state))) == 5  # within the default limits every message is read
    assert state.chunk_count == len(s.chunk_indexes) and len(state.channels) == 5
    log = open_log(path, limits)
    with pytest.raises(LimitExceededError, match=rf"{what}, over the limit of 3 \(McapLimits.max_{what}\)"):
        list(log.iter_decoded())
    relaxed = limits.replace(**{f"max_{what}": 5})  # exactly at the limit is allowed
    assert list(open_log(path, relaxed)._iter_records(_PassState())) != []


def rig_dir_of():
    from tests.conftest import RIGS

    return RIGS


def _log_with_a_broken_image(tmp_path, rig):
    """Two frames of ``rig`` whose second frame's first camera has image data shorter than its header says."""
    from mcap_ros2.writer import Writer

    from calibbev.data.mcap_write import ROS2_MSGDEFS

    p = tmp_path / "m.mcap"
    frames = make_frames(rig, 2, seed=1)
    write_log(p, rig, frames)
    # append a third frame by hand with a broken image on the first camera
    q = tmp_path / "m2.mcap"
    with open(q, "wb") as f:
        w = Writer(f)
        img = w.register_msgdef("sensor_msgs/msg/Image", ROS2_MSGDEFS["sensor_msgs/msg/Image"])
        pc = w.register_msgdef("sensor_msgs/msg/PointCloud2", ROS2_MSGDEFS["sensor_msgs/msg/PointCloud2"])
        for k, fr in enumerate(frames):
            t = fr.timestamp_ns
            hdr = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "lidar_top"}
            pts = fr.clouds["lidar_top"].points
            fields = [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1}
                      for i, n in enumerate(("x", "y", "z", "intensity"))]
            w.write_message("/lidar_top/points", pc, {"header": hdr, "height": 1, "width": len(pts), "fields": fields,
                                                      "is_bigendian": False, "point_step": 16,
                                                      "row_step": 16 * len(pts), "data": pts.tobytes(),
                                                      "is_dense": True}, log_time=t)
            for c in rig.cameras:
                data = fr.images[c.id].image.tobytes()
                if k == 1 and c.id == rig.cameras[0].id:
                    data = data[:100]
                w.write_message(c.topic, img, {"header": {**hdr, "frame_id": c.frame_id}, "height": 48, "width": 64,
                                               "encoding": "rgb8", "is_bigendian": 0, "step": 192, "data": data},
                                log_time=t)
        w.finish()
    return q


def test_corrupt_message_payload_is_counted_not_fatal(tmp_path, rig):
    """A camera message whose image data is shorter than its header says: counted as a decode error."""
    log = open_log(_log_with_a_broken_image(tmp_path, rig))
    got = list(iter_frames(log, rig, SyncOptions(allow_partial=False)))  # every camera required
    assert len(got) == 1
    rep = log.sync_report
    topic = rig.cameras[0].topic
    assert rep.skipped_sweeps == {f"decode_error:{topic}": 1}
    assert rep.decode_errors == {topic: 1} and "needs" in rep.errors[0]
    got = list(iter_frames(log, rig, SyncOptions(required_cameras=[c.id for c in rig.cameras[1:]])))
    assert len(got) == 2 and rig.cameras[0].id not in got[1].images
    assert log.sync_report.missing == {rig.cameras[0].id: 1}
    got = list(iter_frames(log, rig))  # by default the frame keeps its readable cameras
    assert len(got) == 2 and sorted(got[1].images) == sorted(c.id for c in rig.cameras[1:])
    assert log.sync_report.decode_errors == {topic: 1}


def test_a_deferred_broken_picture_fails_at_its_first_use_and_is_counted(tmp_path, rig):
    """With ``defer_images`` the frames come without pixels; a broken picture raises the decode error when first
    used, and the report counts it then; the good pictures are those an eager read gives."""
    from calibbev.data.mcap_decode import MessageDecodeError

    path = _log_with_a_broken_image(tmp_path, rig)
    eager = list(iter_frames(open_log(path), rig))
    log = open_log(path)
    got = list(iter_frames(log, rig, defer_images=True))
    assert len(got) == 2 and all(sorted(f.images) == sorted(c.id for c in rig.cameras) for f in got)
    assert not any(im.decoded for f in got for im in f.images.values())
    assert log.sync_report.decode_errors == {}  # nothing decoded yet
    broken = got[1].images[rig.cameras[0].id]
    assert (broken.width, broken.height) == (64, 48)  # the size the message and the rig give, without decoding
    with pytest.raises(MessageDecodeError, match="needs"):
        broken.image  # noqa: B018
    assert log.sync_report.decode_errors == {rig.cameras[0].topic: 1}
    assert log.sync_report.skipped_images == {f"decode_error:{rig.cameras[0].topic}": 1}
    for f, e in zip(got, eager, strict=True):
        for c, im in e.images.items():
            np.testing.assert_array_equal(f.images[c].image, im.image)


def test_a_deferred_picture_is_decoded_once_and_must_have_its_promised_size():
    """CameraImage.deferred: the loader runs at the first use only; a picture of another size than promised is a
    CorruptFileError naming both sizes; a deferred image without a size, or pixels that are no RGB image, are
    refused."""
    from calibbev.errors import ShapeError

    calls = []

    def load():
        calls.append(1)
        return np.zeros((4, 6, 3), np.uint8)

    im = CameraImage.deferred(load, 7, 6, 4)
    assert (im.width, im.height, im.decoded, calls) == (6, 4, False, [])
    assert im.image.shape == (4, 6, 3) and im.image is im.image and calls == [1] and im.decoded
    wrong = CameraImage.deferred(load, 7, 8, 4)
    with pytest.raises(CorruptFileError, match=r"6x4.*8x4"):
        wrong.image  # noqa: B018
    assert not wrong.decoded
    with pytest.raises(ShapeError, match="needs its size"):
        CameraImage.deferred(load, 7, 0, 4)
    with pytest.raises(ShapeError, match="uint8 RGB"):
        CameraImage.deferred(lambda: np.zeros((4, 6), np.uint8), 7, 6, 4).image  # noqa: B018
