"""Video camera topics (``foxglove.CompressedVideo`` / ``foxglove_msgs/msg/CompressedVideo``): written by the MCAP
writer, decoded in stream order, each message given its own picture (also with B-frames), and damaged or cut streams
refused picture by picture rather than concealed."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from calibbev.data.mcap_decode import ImageMessage, MessageDecodeError, MessageDecoder
from calibbev.data.mcap_frames import iter_frames
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_rig import draft_rig_from_log
from calibbev.data.mcap_write import ENCODINGS, McapLogWriter, write_log
from calibbev.data.video import VideoEncoder, video_format
from calibbev.errors import BadInputError, LimitExceededError, UnsupportedFormatError
from tests.calibbev.data.mcap_testlib import make_frames, small_rig

av = pytest.importorskip("av")
W, H = 96, 64


def _picture(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A smooth image that differs from frame to frame (a bar that moves, a level that changes): codecs keep it
    close, and frame i is told from frame j by its bar."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 2, yy * 3, np.full_like(xx, 9 * i % 250)], -1).astype(np.uint8)
    x0 = (3 * i) % (w - 16)  # (unique for i < 26 at 96 px)
    img[:, x0:x0 + 12] = (250, 250, 250)
    return img


def _identify(rgb: np.ndarray, n: int) -> int:
    """Which ``_picture(i)`` (i < n) ``rgb`` is closest to."""
    return int(np.argmin([np.abs(rgb.astype(int) - _picture(i, rgb.shape[1], rgb.shape[0])).mean()
                          for i in range(n)]))


def _packets(n: int, *, b_frames: int = 0, gop: int = 10) -> list[tuple[bytes, int]]:
    """``(packet, picture index)`` in decode order from libx264 (``b_frames`` > 0 reorders them)."""
    enc = av.CodecContext.create("libx264", "w")
    enc.width, enc.height, enc.pix_fmt = W, H, "yuv420p"
    enc.time_base = Fraction(1, 30)
    enc.gop_size, enc.max_b_frames = gop, b_frames
    enc.options = {"preset": "veryfast"} if b_frames else {"tune": "zerolatency", "preset": "veryfast"}
    out = []
    for i in range(n):
        f = av.VideoFrame.from_ndarray(_picture(i), format="rgb24")
        f.pts = i
        out += [(bytes(p), int(p.pts)) for p in enc.encode(f)]
    out += [(bytes(p), int(p.pts)) for p in enc.encode(None)]
    return out


def _write_video(path, packets, *, encoding="protobuf", fmt="h264", topic="/cam/video"):
    """One ``foxglove.CompressedVideo`` message per packet, in the order given, stamped by picture index."""
    from calibbev.data import mcap_write as mw

    with open(path, "wb") as f:
        backend = (mw._ProtobufBackend if encoding == "protobuf" else mw._JsonBackend)(f, "zstd", 1 << 20)
        for k, (data, pts) in enumerate(packets):
            backend._write(topic, "foxglove.CompressedVideo", {
                "timestamp": {"sec": 100 + pts, "nsec": 0}, "frame_id": "cam", "data": data, "format": fmt,
            }, k + 1)
        backend.finish()
    return path


def _decode(path, decoder: MessageDecoder | None = None):
    """``(ImageMessage | MessageDecodeError)`` per message, in file order."""
    from mcap.reader import make_reader

    dec = decoder or MessageDecoder()
    out = []
    with open(path, "rb") as f:
        for schema, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            try:
                out.append(dec.decode(schema, ch, msg))
            except MessageDecodeError as exc:
                out.append(exc)
    return out


def _refusal(m) -> str | None:
    """Why a message's picture is refused (at decode or at ``to_rgb``), or None when it decodes."""
    if isinstance(m, MessageDecodeError):
        return str(m)
    try:
        m.to_rgb()
    except MessageDecodeError as exc:
        return str(exc)
    return None


def test_video_format_names():
    assert [video_format(f) for f in ("h264", "H.264", "AVC", "h265", "HEVC", "vp9", "AV1", "")] == [
        "h264", "h264", "h264", "h265", "hevc", "vp9", "av1", None]


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_each_message_gets_its_own_picture(tmp_path, encoding):
    pk = _packets(14, gop=5)
    got = _decode(_write_video(tmp_path / "v.mcap", pk, encoding=encoding))
    assert len(got) == 14
    for (_, pts), m in zip(pk, got, strict=True):
        assert isinstance(m, ImageMessage) and m.is_video and m.encoding == "h264"
        assert (m.width, m.height) == (W, H)  # known once decoded (no decoder delay without B-frames)
        assert m.stamp_ns == (100 + pts) * 1_000_000_000
        rgb = m.to_rgb()
        assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
        assert np.abs(rgb.astype(int) - _picture(pts).astype(int)).mean() < 4
        assert _identify(rgb, 14) == pts


def test_b_frames_are_matched_to_their_own_packets(tmp_path):
    pk = _packets(12, b_frames=2)
    assert [p for _, p in pk] != sorted(p for _, p in pk)  # the encoder really reordered them
    dec = MessageDecoder()
    got = _decode(_write_video(tmp_path / "b.mcap", pk), dec)
    # pictures the decoder still holds at the end come out when asked for (it is drained)
    for (_, pts), m in zip(pk, got, strict=True):
        assert isinstance(m, ImageMessage)
        assert _identify(m.to_rgb(), 12) == pts


def test_a_stream_read_from_mid_gop_decodes_from_its_next_keyframe(tmp_path):
    pk = _packets(20, gop=10)
    got = _decode(_write_video(tmp_path / "cut.mcap", pk[3:]))
    # packets 3..9 reference the lost keyframe: refused (no parameter sets yet) or, decoded, refused as pictures
    for m in got[:7]:
        assert "keyframe" in (_refusal(m) or "decoded")
    for (_, pts), m in zip(pk[10:], got[7:], strict=True):
        assert isinstance(m, ImageMessage) and _identify(m.to_rgb(), 20) == pts


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_a_damaged_packet_and_the_pictures_that_reference_it_are_refused(tmp_path, damage):
    pk = _packets(20, gop=10)
    data, pts = pk[4]
    bad = bytes(np.random.default_rng(0).integers(0, 256, len(data), dtype=np.uint8)) if damage == "garbage" \
        else data[: len(data) // 2]
    got = _decode(_write_video(tmp_path / "d.mcap", [*pk[:4], (bad, pts), *pk[5:]]))
    for (_, p), m in zip(pk[:4], got[:4], strict=True):
        assert _identify(m.to_rgb(), 20) == p
    for m in got[4:10]:  # the damaged one and every P-frame up to the next keyframe
        assert _refusal(m) is not None
    for (_, p), m in zip(pk[10:], got[10:], strict=True):
        assert _identify(m.to_rgb(), 20) == p


def test_av1_streams_decode_picture_by_picture(tmp_path):
    # SVT-AV1 returns its packets late (so the writer does not record AV1); the reader gets them one per message
    enc = av.CodecContext.create("libsvtav1", "w")
    enc.width, enc.height, enc.pix_fmt = W, H, "yuv420p"
    enc.time_base, enc.gop_size = Fraction(1, 30), 4
    enc.options = {"preset": "12"}
    pk = []
    for i in range(9):
        f = av.VideoFrame.from_ndarray(_picture(i), format="rgb24")
        f.pts = i
        pk += [(bytes(p), int(p.pts)) for p in enc.encode(f)]
    pk += [(bytes(p), int(p.pts)) for p in enc.encode(None)]
    got = _decode(_write_video(tmp_path / "a.mcap", pk, fmt="av1"))
    for (_, pts), m in zip(pk, got, strict=True):
        assert isinstance(m, ImageMessage) and m.encoding == "av1" and (m.width, m.height) == (W, H)
        assert _identify(m.to_rgb(), 9) == pts
    cut = _decode(_write_video(tmp_path / "c.mcap", pk[1:], fmt="av1"))  # no sequence header, no keyframe
    assert all(_refusal(m) is not None for m in cut[:3])


def test_unsupported_and_empty_video_messages(tmp_path):
    pk = _packets(2)
    with pytest.raises(UnsupportedFormatError, match="mjpeg2000"):
        _decode(_write_video(tmp_path / "u.mcap", pk, fmt="mjpeg2000"))
    got = _decode(_write_video(tmp_path / "e.mcap", [(b"", 0), *pk]))
    assert isinstance(got[0], MessageDecodeError) and "empty packet" in str(got[0])
    assert _identify(got[1].to_rgb(), 2) == 0


def test_stamps_only_decoder_skips_pictures(tmp_path):
    got = _decode(_write_video(tmp_path / "s.mcap", _packets(3)), MessageDecoder(decode_video=False))
    assert all(isinstance(m, ImageMessage) and m.width == 0 for m in got)
    with pytest.raises(MessageDecodeError, match="without its stream"):
        got[0].to_rgb()


def test_a_picture_over_the_limits_is_refused(tmp_path):
    from calibbev.data.mcap_decode import McapLimits

    with pytest.raises(LimitExceededError, match="96x64"):
        _decode(_write_video(tmp_path / "l.mcap", _packets(2)),
                MessageDecoder(McapLimits(max_image_width=64, max_image_height=64)))


@pytest.fixture(scope="module")
def rig(rigs_dir):
    return small_rig(rigs_dir, width=W, height=H, n_cameras=3)


@pytest.mark.parametrize(("encoding", "fmt"), [*((e, "h264") for e in ENCODINGS), ("foxglove-protobuf", "h265"),
                                               ("ros2", "vp9")])
def test_writer_round_trip_through_frames_and_the_drafted_rig(tmp_path, rig, encoding, fmt):
    frames = make_frames(rig, 7, seed=2)
    for i, f in enumerate(frames):
        for k, img in enumerate(f.images.values()):
            img.image[:] = _picture(i + 3 * k)
    with McapLogWriter(tmp_path / "v.mcap", rig, encoding=encoding, image_format=fmt,
                       video_keyframe_interval=3) as w:
        for f in frames:
            w.write_frame(f)
    log = open_log(tmp_path / "v.mcap")
    kinds = {t.name: (t.kind, t.schema) for t in log.inventory().topics}
    for c in rig.cameras:
        assert kinds[c.topic][0] == "image" and "CompressedVideo" in kinds[c.topic][1]
    got = list(iter_frames(log, rig))
    assert [g.timestamp_ns for g in got] == [f.timestamp_ns for f in frames]
    for g, f in zip(got, frames, strict=True):
        for cid, img in f.images.items():
            assert g.images[cid].stamp_ns == img.stamp_ns
            assert np.abs(g.images[cid].image.astype(int) - img.image.astype(int)).mean() < 4
    assert log.sync_report.frames_synced == 7 and log.sync_report.complete
    drafted = draft_rig_from_log(tmp_path / "v.mcap")
    assert {(s.intrinsics.width, s.intrinsics.height) for s in drafted.cameras} == {(W, H)}


@pytest.mark.parametrize("fmt", ["h264", "h265", "vp9"])
def test_odd_sized_images_are_written_as_4_4_4(tmp_path, rigs_dir, fmt):
    odd = small_rig(rigs_dir, width=W + 1, height=H - 1, n_cameras=1)
    frames = make_frames(odd, 2)
    for i, f in enumerate(frames):
        for img in f.images.values():
            img.image[:] = _picture(i, W + 1, H - 1)
    got = list(iter_frames(open_log(write_log(tmp_path / "o.mcap", odd, frames, image_format=fmt)), odd))
    for i, g in enumerate(got):
        (img,) = g.images.values()
        assert img.image.shape == (H - 1, W + 1, 3)
        assert np.abs(img.image.astype(int) - _picture(i, W + 1, H - 1).astype(int)).mean() < 4


def test_writer_refuses_what_video_cannot_hold(tmp_path, rigs_dir):
    odd = small_rig(rigs_dir, width=W + 1, height=H, n_cameras=1)
    with pytest.raises(BadInputError, match="keyframe_interval"):
        McapLogWriter(tmp_path / "k.mcap", odd, image_format="h264", video_keyframe_interval=0)
    enc = VideoEncoder("/x", keyframe_interval=2)
    enc.encode(_picture(0))
    with pytest.raises(BadInputError, match="the stream is 96x64"):
        enc.encode(_picture(0, 64, 48))
    with pytest.raises(BadInputError, match="cannot be written"):
        VideoEncoder("/x", "av1")


def test_dry_run_sync_of_a_video_log_reads_stamps_without_decoding(tmp_path, rig, monkeypatch):
    from calibbev.data import video
    from calibbev.data.mcap_frames import sync

    frames = make_frames(rig, 3, seed=4)
    for f in frames:
        for img in f.images.values():
            img.image[:] = _picture(1)
    write_log(tmp_path / "v.mcap", rig, frames, image_format="h264")

    def no_decoding(self, msg):
        raise AssertionError("a dry run decoded a video packet")

    monkeypatch.setattr(video.VideoDecoder, "push", no_decoding)
    report = sync(open_log(tmp_path / "v.mcap"), rig)
    assert report.frames_synced == 3


_FFMPEG_PACKET = ("std_msgs/Header header\nint32 width\nint32 height\nstring encoding\nuint64 pts\nuint8 flags\n"
                  "bool is_bigendian\nuint8[] data\n" + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time "
                  "stamp\nstring frame_id\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec")


def _write_ffmpeg_packets(path, packets, encoder="libx264", width=W, height=H):
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("ffmpeg_image_transport_msgs/msg/FFMPEGPacket", _FFMPEG_PACKET)
        for k, (data, pts) in enumerate(packets):
            w.write_message("/cam/image_raw/ffmpeg", schema, {
                "header": {"stamp": {"sec": 100 + pts, "nanosec": 0}, "frame_id": "cam"}, "width": width,
                "height": height, "encoding": encoder, "pts": pts, "flags": 0, "is_bigendian": False, "data": data,
            }, log_time=k + 1, publish_time=k + 1)
        w.finish()
    return path


def test_ros_ffmpeg_image_transport_packets(tmp_path):
    pk = _packets(6, gop=3)
    got = _decode(_write_ffmpeg_packets(tmp_path / "f.mcap", pk))
    for (_, pts), m in zip(pk, got, strict=True):
        assert isinstance(m, ImageMessage) and m.encoding == "h264" and (m.width, m.height) == (W, H)
        assert _identify(m.to_rgb(), 6) == pts
    with pytest.raises(UnsupportedFormatError, match="mjpeg"):
        _decode(_write_ffmpeg_packets(tmp_path / "m.mcap", pk, encoder="mjpeg"))
    with pytest.raises(LimitExceededError):
        _decode(_write_ffmpeg_packets(tmp_path / "l.mcap", pk, width=100_000))


@pytest.mark.parametrize("preroll_ns", [0, None])
def test_a_window_that_opens_mid_gop_decodes_from_the_keyframe_before_it(tmp_path, rig, preroll_ns):
    from calibbev.data.mcap_sync import SyncOptions

    frames = make_frames(rig, 12, seed=5, cam_offsets_ns={c.id: 0 for c in rig.cameras})
    for i, f in enumerate(frames):
        for img in f.images.values():
            img.image[:] = _picture(i)
    with McapLogWriter(tmp_path / "g.mcap", rig, image_format="h264", video_keyframe_interval=10) as w:
        for f in frames:
            w.write_frame(f)
    opts = SyncOptions(tolerance_ns=20_000_000, start_ns=frames[5].timestamp_ns - 1_000_000,
                       **({} if preroll_ns is None else {"video_preroll_ns": preroll_ns}))
    log = open_log(tmp_path / "g.mcap")
    got = {g.timestamp_ns: g for g in iter_frames(log, rig, opts)}
    # keyframes at images 0 and 10: without a preroll, images 5-9 follow no keyframe the reader has seen
    decoded = [i for i in range(5, 12) if frames[i].timestamp_ns in got]
    if preroll_ns == 0:
        assert decoded == [10, 11]
        assert log.sync_report.skipped_images or log.sync_report.sweeps_skipped
    else:
        assert decoded == list(range(5, 12))
        for i in decoded:
            for img in got[frames[i].timestamp_ns].images.values():
                assert _identify(img.image, 12) == i


def test_video_packets_published_as_compressed_image(tmp_path):
    """Some drivers publish H.264 packets as ``CompressedImage`` with format ``h264``: read as a stream too."""
    from calibbev.data import mcap_write as mw

    pk = _packets(5, gop=3)
    with open(tmp_path / "ci.mcap", "wb") as f:
        backend = mw._ProtobufBackend(f, "zstd", 1 << 20)
        for k, (data, pts) in enumerate(pk):
            backend._write("/cam/compressed", "foxglove.CompressedImage", {
                "timestamp": {"sec": 100 + pts, "nsec": 0}, "frame_id": "cam", "data": data, "format": "h264"}, k + 1)
        backend.finish()
    got = _decode(tmp_path / "ci.mcap")
    for (_, pts), m in zip(pk, got, strict=True):
        assert isinstance(m, ImageMessage) and m.is_video and _identify(m.to_rgb(), 5) == pts


def _nal_units(packet: bytes) -> list[bytes]:
    """An Annex B packet's NAL units, each with its 4-byte start code."""
    starts = [i for i in range(len(packet) - 3) if packet[i:i + 3] == b"\x00\x00\x01"]
    starts = [i - 1 if i and packet[i - 1] == 0 else i for i in starts]
    return [b"\x00\x00\x00\x01" + packet[a:b].lstrip(b"\x00")[1:] if packet[a:b].startswith(b"\x00\x00\x00\x01")
            else b"\x00\x00\x00\x01" + packet[a + 3:b] for a, b in zip(starts, [*starts[1:], len(packet)],
                                                                         strict=True)]


def test_a_message_of_parameter_sets_alone_does_not_stall_the_stream(tmp_path):
    """Some recorders write the SPS/PPS of a keyframe as a message of its own: it gets no picture (refused once the
    decoder is past it, without draining), and every other message still gets its own."""
    pk = _packets(24, gop=30)
    nals = _nal_units(pk[0][0])
    kinds = [n[4] & 0x1F for n in nals]
    assert 7 in kinds and 8 in kinds and 5 in kinds  # SPS, PPS, IDR
    config = b"".join(n for n, k in zip(nals, kinds, strict=True) if k in (7, 8))
    picture = b"".join(n for n, k in zip(nals, kinds, strict=True) if k not in (7, 8))
    got = _decode(_write_video(tmp_path / "ps.mcap", [(config, 0), (picture, 0), *pk[1:]]))
    assert _refusal(got[0]) is not None  # (FFmpeg refuses a packet with no picture in it)
    for (_, pts), m in zip([(picture, 0), *pk[1:]], got[1:], strict=True):
        assert _identify(m.to_rgb(), 24) == pts


@pytest.mark.parametrize("unit", [b"\x00\x00\x00\x01\x09\xf0", b"\x00\x00\x00\x01\x06\x05\x01\x00\x80",
                                  b"\x00\x00\x00\x01\x0a"], ids=["delimiter", "sei", "end_of_sequence"])
def test_a_message_without_a_slice_mid_gop_loses_no_picture(tmp_path, unit):
    """An access-unit delimiter, an SEI or an end-of-sequence unit alone in a message mid-GOP: that message has no
    picture (refused by FFmpeg, or given none and refused once the decoder is 16 packets past it, without draining
    it), and the P-frames after it still decode; a damaged slice in its place would have stopped them."""
    from mcap.reader import make_reader

    from calibbev.data.video import carries_picture

    pk = _packets(30, gop=40)
    assert not carries_picture("h264", unit) and carries_picture("h264", pk[3][0])
    path = _write_video(tmp_path / "u.mcap", [*pk[:4], (unit, 3), *pk[4:]])
    dec, got = MessageDecoder(), []
    with open(path, "rb") as f:
        for k, (schema, ch, msg) in enumerate(make_reader(f).iter_messages(log_time_order=False)):
            try:
                got.append(dec.decode(schema, ch, msg))
            except MessageDecodeError as exc:
                got.append(exc)
            if k == 24:  # asked for while the stream goes on: refused without draining the decoder
                assert _refusal(got[4]) is not None
    rest = [m for k, m in enumerate(got) if k != 4]
    for (_, pts), m in zip(pk, rest, strict=True):  # (a drain at message 24 would have cost the P-frames after it)
        assert _identify(m.to_rgb(), 30) == pts


def test_real_hd_surround_frames_through_the_video_path(tmp_path, real_data):
    """The DDAD scene's six 1936x1216 cameras written as H.264 streams and read back through the frame reader: every
    image comes back with its stamp and close to the original (real texture, not the smooth test pictures)."""
    from calibbev.data.dgp import DgpSceneSource

    scene = real_data / "dgp_ddad_test_scene" / "scene_02"
    if not scene.is_dir():
        pytest.skip(f"{scene} is absent")
    src = DgpSceneSource(scene)
    frames = list(src)
    path = write_log(tmp_path / "ddad.mcap", src.rig, frames, encoding="foxglove-protobuf", image_format="h264")
    got = list(iter_frames(open_log(path), src.rig))
    assert [g.timestamp_ns for g in got] == [f.timestamp_ns for f in frames]
    for g, f in zip(got, frames, strict=True):
        assert set(g.images) == set(f.images) and len(f.images) == 6
        for cid, img in f.images.items():
            assert g.images[cid].stamp_ns == img.stamp_ns
            a, b = g.images[cid].image.astype(np.float64), img.image.astype(np.float64)
            assert a.shape == b.shape == (1216, 1936, 3)
            psnr = 10 * np.log10(255.0 ** 2 / np.mean((a - b) ** 2))
            assert psnr > 30, (cid, psnr)  # crf 18 on real texture: 32-35 dB measured; another frame's is far lower
