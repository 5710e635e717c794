"""``calibbev inspect``: the JSON document (keys, counts, sync report), the tables, and broken files."""

from __future__ import annotations

import json

import pytest

from calibbev.cli import main
from calibbev.data.mcap_write import write_log
from tests.calibbev.data.mcap_testlib import T0, chunk_offsets, make_frames, small_rig


@pytest.fixture(scope="module")
def setup(tmp_path_factory, rigs_dir):
    d = tmp_path_factory.mktemp("inspect")
    rig = small_rig(rigs_dir, n_cameras=2)
    frames = make_frames(rig, 5, seed=1)
    del frames[2].images[rig.cameras[1].id]  # one sweep without its second camera
    path = write_log(d / "log.mcap", rig, frames, encoding="foxglove-json", chunk_size=10_000)
    rig_path = d / "rig.json"
    rig.save(rig_path)
    return d, rig, frames, path, rig_path


def _json(capsys, *argv):
    rc = main(["inspect", *map(str, argv), "--json"])
    out = capsys.readouterr()
    return rc, json.loads(out.out), out.err


def test_json_document(capsys, setup):
    _, rig, frames, path, rig_path = setup
    for extra in ([], ["--rig", rig_path], ["--decode"]):
        rc, doc, _ = _json(capsys, path, *extra, "--all-cameras")
        assert rc == 0
        assert {"topics", "start_ns", "end_ns", "sensors_matched", "frames_synced", "skipped"} <= set(doc)
        topics = {t["name"]: t for t in doc["topics"]}
        assert set(topics[rig.cameras[0].topic]) == {"name", "schema", "encoding", "count"}
        assert topics[rig.cameras[0].topic] == {"name": rig.cameras[0].topic, "schema": "foxglove.RawImage",
                                                "encoding": "json", "count": 5}
        assert topics[rig.cameras[1].topic]["count"] == 4
        assert topics["/tf_static"]["schema"] == "foxglove.FrameTransforms"
        assert doc["start_ns"] == T0 and doc["end_ns"] == frames[-1].timestamp_ns + 1_000_000
        assert doc["frames_synced"] == 4
        assert doc["skipped"]["sweeps"] == {f"no_image:{rig.cameras[1].id}": 1}
        assert doc["skipped"]["images"] == {f"sweep_skipped:{rig.cameras[0].id}": 1}
        assert set(doc["sensors_matched"]) == set(rig.sensor_ids)
        assert doc["sensors_matched"]["lidar_top"] == {"topic": "/lidar_top/points", "by": "topic", "messages": 5}
        assert doc["summary_present"] is True and doc["warnings"] == [] and doc["complete"] is True
        assert doc["rig_source"] == ("file" if extra[:1] == ["--rig"] else "embedded")
    rc, doc, _ = _json(capsys, path, "--max-frames", "3")  # by default a frame keeps the cameras it has
    assert rc == 0 and doc["frames_synced"] == 3 and doc["sync"]["missing"] == {rig.cameras[1].id: 1}
    assert doc["skipped"]["cameras"] == {f"missing:{rig.cameras[1].id}": 1}
    timing = doc["sync"]["timing"]  # the sweep period and each camera's offset to the sweep
    assert timing["period_ms"] == pytest.approx(100.0) and timing["stamp_marks"] == "middle"  # all near the stamp
    for k, c in enumerate(rig.cameras):  # make_frames stamps camera k k ms after its sweep
        assert doc["sync"]["offsets_ms"][c.id]["median"] == pytest.approx(k, abs=0.01)
        assert doc["sync"]["offsets_ms"][c.id]["spread"] == pytest.approx(0.0, abs=0.01)


def test_no_rig_reports_inventory_only(capsys, setup, tmp_path):
    _, rig, frames, _, _ = setup
    cams_only = type(frames[0])(frames[0].timestamp_ns, frames[0].images, {})
    p = write_log(tmp_path / "cams_only.mcap", rig, [cams_only], embed_rig=False)
    rc, doc, _ = _json(capsys, p)  # a camera-only rig can be drafted, but there is no LiDAR to sync on
    assert rc == 0 and doc["frames_synced"] == 0 and doc["rig_source"] == "drafted"
    assert any("no LiDAR" in n for n in doc["notes"]), doc["notes"]
    assert len(doc["topics"]) == 2 * len(rig.cameras) + 1

    from mcap.writer import Writer

    q = tmp_path / "other.mcap"
    with open(q, "wb") as f:
        w = Writer(f)
        w.start("", "test")
        cid = w.register_channel("/chatter", "json", w.register_schema("std_msgs/String", "jsonschema", b"{}"))
        for i in range(3):
            w.add_message(cid, T0 + i, b'{"data": "hi"}', T0 + i)
        w.finish()
    rc, doc, _ = _json(capsys, q)
    assert rc == 0 and doc["frames_synced"] == 0 and doc["rig_source"] is None and doc["sync"] is None
    assert doc["topics"] == [{"name": "/chatter", "schema": "std_msgs/String", "encoding": "json", "count": 3}]
    assert any("could be drafted" in n for n in doc["notes"]), doc["notes"]
    assert doc["sensors_matched"] == {} and doc["skipped"] == {"sweeps": {}, "images": {}}


def test_tables_are_readable(capsys, setup):
    _, rig, _, path, _ = setup
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert rig.cameras[0].topic in out and "foxglove.RawImage" in out
    assert "frames synced: 5 of 5 sweeps" in out and f"missing:{rig.cameras[1].id} x1" in out
    assert "sweep period 100 ms" in out and "offset ms (median)" in out
    assert main(["inspect", str(path), "--all-cameras"]) == 0
    out = capsys.readouterr().out
    assert "frames synced: 4 of 5 sweeps" in out and f"no_image:{rig.cameras[1].id} x1" in out


def test_broken_files_exit_non_zero_with_the_reason(capsys, setup, tmp_path):
    _, _, _, path, _ = setup
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert main(["inspect", str(empty), "--json"]) == 2
    assert "empty file" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path / "missing.mcap")]) == 2
    assert "not found" in capsys.readouterr().err
    data = path.read_bytes()
    start, length = chunk_offsets(path)[-2]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:start + length // 2])
    rc, doc, err = _json(capsys, cut, "--all-cameras")
    assert rc == 1 and "damaged" in err and "truncated" in err
    assert doc["summary_present"] is False and doc["complete"] is False
    assert any("salvaged" in w for w in doc["warnings"])
    assert 0 < doc["frames_synced"] < 5
