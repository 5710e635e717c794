"""Frame-source specs and the one place that opens them (calibbev.engine.sources): the time window on MCAP log time
(never on header stamps), on a folder's own stamps, and frame folders listed by a manifest."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from calibbev.data.files import MANIFEST_NAME, FrameManifest
from calibbev.data.mcap_log import open_log
from calibbev.data.mcap_sync import SyncOptions
from calibbev.data.mcap_write import write_log
from calibbev.engine import FolderSource, McapSource, TimeWindow, open_source
from calibbev.engine.sources import frames_of
from calibbev.errors import BadInputError, CorruptFileError
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SimConfig
from calibbev.sim.simulate import simulate

LAG_NS = 500_000_000  # the recorder stores every message 0.5 s after its header stamp
N = 4  # 0.3 s of frames at 10 Hz: shorter than the lag


@pytest.fixture(scope="module")
def rig(tiny_rig_path):
    return Rig.load(tiny_rig_path)


@pytest.fixture(scope="module")
def frames(rig):
    cfg = SimConfig(lidar=BeamPattern.uniform(8, -20.0, 5.0, 2.0))
    return list(simulate(rig, N, seed=4, config=cfg))


@pytest.fixture(scope="module")
def lagging_log(tmp_path_factory, rig, frames):
    return write_log(tmp_path_factory.mktemp("lag") / "lag.mcap", rig, frames, image_format="png",
                     log_delay_ns=LAG_NS)


def _read(spec, rig=None):
    src = open_source(spec, rig)
    return src, list(src)


def test_the_writer_puts_header_stamps_behind_log_time(lagging_log, frames):
    inv = open_log(lagging_log).inventory()
    assert inv.start_ns == frames[0].timestamp_ns + LAG_NS  # log time = header stamp + the lag


def test_an_mcap_window_is_on_log_time_not_on_header_stamps(lagging_log, rig, frames):
    stamps = [f.timestamp_ns for f in frames]
    log_times = [t + LAG_NS for t in stamps]
    whole = TimeWindow(start_ns=log_times[0], end_ns=log_times[-1] + 1)
    _, got = _read(McapSource(path=lagging_log, window=whole), rig)
    assert [f.timestamp_ns for f in got] == stamps  # every frame, with its header stamp
    half = TimeWindow(start_ns=log_times[N // 2], end_ns=log_times[-1] + 1)
    _, got = _read(McapSource(path=lagging_log, window=half), rig)
    assert [f.timestamp_ns for f in got] == stamps[N // 2:]
    # the header stamps' own range is 0.5 s before the log: on log time it holds no sweep at all
    early = TimeWindow(start_ns=stamps[0], end_ns=stamps[-1] + 1)
    _, got = _read(McapSource(path=lagging_log, window=early), rig)
    assert got == []
    # no window: everything; and a source can be iterated again (a fresh pass each time)
    src, got = _read(McapSource(path=lagging_log), rig)
    assert len(got) == N and len(list(src)) == N and src.sync_report.frames_synced == N


def test_an_mcap_source_brings_its_rig_and_takes_the_window_only_once(lagging_log, rig):
    src = open_source(McapSource(path=lagging_log))
    assert src.rig.name == rig.name  # the log's embedded rig
    with pytest.raises(BadInputError, match="window"):
        McapSource(path=lagging_log, sync=SyncOptions(start_ns=1))
    with pytest.raises(BadInputError, match="end_ns"):
        TimeWindow(start_ns=5, end_ns=5)
    with pytest.raises(BadInputError, match="kind"):
        McapSource(path=lagging_log, kind="folder")


def _folder(tmp_path, rig, frames, manifest=False):
    files = []
    for f in frames:
        for cid, img in f.images.items():
            ok, png = cv2.imencode(".png", img.image[:, :, ::-1])
            assert ok
            files.append((cid, f.index, img.stamp_ns, ".png", png.tobytes()))
        for lid, sweep in f.clouds.items():
            files.append((lid, f.index, sweep.stamp_ns, ".bin", sweep.points.astype("<f4").tobytes()))
    entries = []
    for k, (sid, idx, stamp, ext, data) in enumerate(files):
        name = f"{k:04d}{ext}" if manifest else f"{sid}__{idx}__{stamp}{ext}"
        (tmp_path / name).write_bytes(data)
        entries.append({"file": name, "sensor_id": sid, "frame_index": idx, "stamp_ns": stamp,
                        "sha256": hashlib.sha256(data).hexdigest()})
    if manifest:
        (tmp_path / MANIFEST_NAME).write_text(json.dumps({"point_fields": 4, "files": entries}))
    return tmp_path


@pytest.mark.parametrize("manifest", [False, True])
def test_a_folder_window_is_on_the_frames_stamps(tmp_path, rig, frames, manifest):
    folder = _folder(tmp_path, rig, frames, manifest)
    stamps = [f.timestamp_ns for f in frames]
    src, got = _read(FolderSource(path=folder, window=TimeWindow(start_ns=stamps[1], end_ns=stamps[3])), rig)
    assert [f.timestamp_ns for f in got] == stamps[1:3]
    assert src.skipped == {"before_start": 1, "after_end": N - 3}
    for a, b in zip(got, frames[1:3], strict=True):  # the pixels and points read back are the ones written
        np.testing.assert_array_equal(a.clouds["lidar_top"].points, b.clouds["lidar_top"].points)
        np.testing.assert_array_equal(a.images["cam_front"].image, b.images["cam_front"].image)
    with pytest.raises(BadInputError, match="needs a rig"):
        open_source(FolderSource(path=folder))


def test_broken_manifests_are_refused_with_the_reason(tmp_path, rig, frames):
    folder = _folder(tmp_path, rig, frames[:2], manifest=True)
    m = FrameManifest.model_validate_json((folder / MANIFEST_NAME).read_text())
    # a file changed after it was listed: its hash no longer matches when the frame is read
    victim = folder / m.files[0].file
    victim.write_bytes(victim.read_bytes()[:-1] + b"\x00")
    with pytest.raises(CorruptFileError, match="SHA-256"):
        list(open_source(FolderSource(path=folder), rig))

    def rewrite(**change):
        d = json.loads(m.model_dump_json())
        d["files"][1].update(change)
        (folder / MANIFEST_NAME).write_text(json.dumps(d))

    for change, match in (({"file": "../escape.png"}, "plain files"), ({"file": "missing.png"}, "not a file"),
                          ({"sensor_id": "nope"}, "not a sensor"), ({"frame_index": m.files[0].frame_index,
                                                                    "sensor_id": m.files[0].sensor_id},
                                                                   "already has")):
        rewrite(**change)
        with pytest.raises(BadInputError, match=match):
            open_source(FolderSource(path=folder), rig)
    for text in ("{not json", '{"files": "x"}', '{"files": [], "surprise": 1}', '{"files": [{"file": "a.png"}]}'):
        (folder / MANIFEST_NAME).write_text(text)
        with pytest.raises(CorruptFileError, match="not a valid frame manifest"):
            open_source(FolderSource(path=folder), rig)
    (folder / MANIFEST_NAME).write_text(json.dumps({"point_fields": 5, "files": []}))
    with pytest.raises(BadInputError, match="point_fields"):
        open_source(FolderSource(path=folder, point_fields=4), rig)


def test_frames_in_memory_need_a_rig(frames, rig):
    got_rig, got, opened = frames_of(frames, rig)
    assert got_rig is rig and got is frames and opened is None
    with pytest.raises(BadInputError, match="needs a rig"):
        frames_of(frames, None)


def test_an_mcap_data_spec_reads_the_log_with_its_ground_truth(lagging_log, rig, tmp_path):
    """``calibbev train/evaluate --data mcap:LOG[:GT.json]`` reads a log through the same frame pass."""
    from calibbev.data.specs import open_frames

    ds = open_frames(f"mcap:{lagging_log}", "test", max_frames=3)
    assert len(ds) == 3 and all(ds[i].gt_rig is not None for i in range(3))
    assert ds[0].gt_rig.name == rig.name
    bare = write_log(tmp_path / "bare.mcap", rig, [], embed_rig=False)
    with pytest.raises(BadInputError, match="no ground-truth rig"):
        open_frames(f"mcap:{bare}", "test")


def test_a_written_frame_folder_reads_back_the_same_frames(tmp_path, rig, frames):
    from calibbev.data.files import write_frame_folder

    folder = write_frame_folder(tmp_path / "f", frames)
    got = list(open_source(FolderSource(path=folder), rig))
    assert [f.index for f in got] == [f.index for f in frames]
    for a, b in zip(got, frames, strict=True):
        assert a.timestamp_ns == b.timestamp_ns and set(a.images) == set(b.images)
        np.testing.assert_array_equal(a.clouds["lidar_top"].points, b.clouds["lidar_top"].points)
        for cid in b.images:
            np.testing.assert_array_equal(a.images[cid].image, b.images[cid].image)
            assert a.images[cid].stamp_ns == b.images[cid].stamp_ns
    with pytest.raises(BadInputError, match="not empty"):
        write_frame_folder(folder, frames)


def _long_drive(rig):
    """12 frames: 3 simulated ones repeated 4 times with stamps moved on (the selection keeps few of them)."""
    from calibbev.data.frame import CameraImage, Frame

    base = list(simulate(rig, 3, seed=9, config=SimConfig(lidar=BeamPattern.uniform(8, -20.0, 5.0, 2.0))))
    period = base[-1].timestamp_ns - base[0].timestamp_ns + 100_000_000
    return [Frame(f.timestamp_ns + k * period, {c: CameraImage(im.image, im.stamp_ns + k * period)
                                                for c, im in f.images.items()},
                  {lid: type(s)(s.points, s.stamp_ns + k * period) for lid, s in f.clouds.items()}, index=3 * k + i)
            for k in range(4) for i, f in enumerate(base)]


def test_the_selection_decodes_only_the_pictures_of_the_frames_it_keeps(tmp_path, rig, monkeypatch):
    """An MCAP log read by the engine's selection: every frame is read (and counted), but only the pictures of the
    frames kept are decoded, and they are those of an eager read; a kept frame whose picture is broken keeps its
    other cameras, with a warning naming the camera."""
    from calibbev.data import mcap_decode
    from calibbev.engine import CalibrationOptions
    from calibbev.engine.selection import select_frames

    path = write_log(tmp_path / "long.mcap", rig, _long_drive(rig), image_format="jpeg")
    decoded = []
    real = mcap_decode.ImageMessage.to_rgb
    monkeypatch.setattr(mcap_decode.ImageMessage, "to_rgb",
                        lambda self, *a, **k: decoded.append(self.stamp_ns) or real(self, *a, **k))
    opts = CalibrationOptions(max_frames=3)
    eager = select_frames(open_source(McapSource(path=path), rig), rig, [rig.lidars[0].id], opts)
    assert eager.seen == 12 and len(decoded) == 12 * len(rig.cameras)  # read without deferring: every picture
    decoded.clear()
    opened = open_source(McapSource(path=path), rig)
    with opened.deferred_pictures():
        sel = select_frames(opened, rig, [rig.lidars[0].id], opts)
    assert not opened._frames.defer_images  # (only within the block)
    assert sel.seen == 12 and sel.skipped == eager.skipped
    assert [f.timestamp_ns for f in sel.frames] == [f.timestamp_ns for f in eager.frames]
    assert len(decoded) == len(sel.frames) * len(rig.cameras) < 12 * len(rig.cameras)  # the kept frames' only
    for f, e in zip(sel.frames, eager.frames, strict=True):
        for c, im in e.images.items():
            np.testing.assert_array_equal(f.images[c].image, im.image)
    # a broken picture in a kept frame: that camera is left out of the frame, with a warning
    def broken(self, *a, **k):
        if self.topic == rig.cameras[0].topic and self.stamp_ns == sel.frames[0].images[rig.cameras[0].id].stamp_ns:
            raise mcap_decode.MessageDecodeError(f"image on {self.topic}: broken on purpose")
        return real(self, *a, **k)

    monkeypatch.setattr(mcap_decode.ImageMessage, "to_rgb", broken)
    opened = open_source(McapSource(path=path), rig)
    with opened.deferred_pictures():
        again = select_frames(opened, rig, [rig.lidars[0].id], opts)
    assert len(again.frames) == len(sel.frames)
    assert rig.cameras[0].id not in again.frames[0].images
    assert sorted(again.frames[0].images) == sorted(c.id for c in rig.cameras[1:])
    assert any(rig.cameras[0].id in w and "broken on purpose" in w for w in again.warnings)
    assert opened.sync_report.decode_errors == {rig.cameras[0].topic: 1}
    # every picture of a kept frame broken: the frame is skipped as unreadable
    monkeypatch.setattr(mcap_decode.ImageMessage, "to_rgb", lambda self, *a, **k: (_ for _ in ()).throw(
        mcap_decode.MessageDecodeError(f"image on {self.topic}: broken on purpose")))
    opened = open_source(McapSource(path=path), rig)
    with opened.deferred_pictures():
        none = select_frames(opened, rig, [rig.lidars[0].id], opts)
    assert none.frames == [] and none.skipped["image_unreadable"] == len(sel.frames)


def test_a_folders_pictures_are_decoded_only_for_the_frames_kept(tmp_path, rig, monkeypatch):
    """A frame folder read by the engine's selection: the pictures of the frames it keeps are decoded, the others'
    never are, and the kept ones equal an eager read's; a kept picture whose file changed after it was listed is
    left out of its frame with a warning (its hash is checked when it is decoded), and a file that is no image at
    all is refused as the frame is read, deferred or not."""
    from calibbev.data import files
    from calibbev.engine import CalibrationOptions
    from calibbev.engine.selection import select_frames

    folder = files.write_frame_folder(tmp_path / "long", _long_drive(rig))
    decoded = []
    real = files.decode_image_bytes
    monkeypatch.setattr(files, "decode_image_bytes", lambda data, name, *a, **k: decoded.append(name) or
                        real(data, name, *a, **k))
    opts = CalibrationOptions(max_frames=3)
    lidar = [rig.lidars[0].id]
    eager = select_frames(open_source(FolderSource(path=folder), rig), rig, lidar, opts)
    assert eager.seen == 12 and len(decoded) == 12 * len(rig.cameras)
    decoded.clear()
    opened = open_source(FolderSource(path=folder), rig)
    with opened.deferred_pictures():
        sel = select_frames(opened, rig, lidar, opts)
    assert not opened._frames.defer_images  # (only within the block)
    assert sel.seen == 12 and sel.skipped == eager.skipped and sel.warnings == []
    assert [f.index for f in sel.frames] == [f.index for f in eager.frames]
    assert len(decoded) == len(sel.frames) * len(rig.cameras) < 12 * len(rig.cameras)
    for f, e in zip(sel.frames, eager.frames, strict=True):
        assert not set(f.images) ^ set(e.images)
        for c, im in e.images.items():
            np.testing.assert_array_equal(f.images[c].image, im.image)

    manifest = FrameManifest.model_validate_json((folder / MANIFEST_NAME).read_text())
    cam = rig.cameras[0].id
    entry = next(e for e in manifest.files if e.sensor_id == cam and e.frame_index == sel.frames[0].index)
    victim = folder / entry.file
    good = victim.read_bytes()
    victim.write_bytes(good[:-20] + bytes(20))  # the same header, other pixels: the hash no longer matches
    opened = open_source(FolderSource(path=folder), rig)
    with opened.deferred_pictures():
        again = select_frames(opened, rig, lidar, opts)
    assert [f.index for f in again.frames] == [f.index for f in sel.frames]
    assert sorted(again.frames[0].images) == sorted(c.id for c in rig.cameras[1:])
    assert any(cam in w and "SHA-256" in w for w in again.warnings)
    with pytest.raises(CorruptFileError, match="SHA-256"):  # an eager read refuses the folder, as before
        select_frames(open_source(FolderSource(path=folder), rig), rig, lidar, opts)

    victim.write_bytes(b"not an image at all")
    opened = open_source(FolderSource(path=folder), rig)
    with opened.deferred_pictures(), pytest.raises(CorruptFileError, match="not a PNG or JPEG"):
        select_frames(opened, rig, lidar, opts)
    victim.write_bytes(good)
