"""Shards: round trip against simulate(), jitter per sequence, LRU, and broken files."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from calibbev.errors import BadInputError, CorruptFileError, NotFoundError, UnsupportedFormatError
from calibbev.rig import Rig
from calibbev.sim.config import BeamPattern, SimConfig
from calibbev.sim.shards import MANIFEST, SEQUENCE_SPACING_NS, JitterSpec, ShardDataset, derive_seed, write_shards
from calibbev.sim.simulate import simulate
from tests.calibbev.sim.test_simulate import small_rig

CFG = SimConfig(lidar=BeamPattern.uniform(8, -20, 5, 2.0))


@pytest.fixture(scope="module")
def rig(rigs_dir) -> Rig:
    return small_rig(Rig.load(rigs_dir / "synthetic_surround6.json"), 0.2)


@pytest.fixture(scope="module")
def png_dir(tmp_path_factory, rig) -> Path:
    out = tmp_path_factory.mktemp("png")
    write_shards(out, rig, 5, 11, frames_per_shard=2, frames_per_scene=3, config=CFG, image_codec="png")
    return out


def expected(rig: Rig, seed: int) -> list:
    later = CFG.replace(start_time_ns=CFG.start_time_ns + SEQUENCE_SPACING_NS)
    return [*simulate(rig, 3, derive_seed(seed, 0), CFG), *simulate(rig, 2, derive_seed(seed, 1), later)]


def test_png_round_trip_is_exact(png_dir, rig):
    ds = ShardDataset(png_dir)
    assert len(ds) == 5
    assert len(ds.shards) == 3 and [s["frames"] for s in ds.shards] == [2, 2, 1]
    for i, want in enumerate(expected(rig, 11)):
        got = ds[i]
        assert got.timestamp_ns == want.timestamp_ns and got.index == i
        assert got.gt_rig == rig
        assert got.meta["scene_seed"] == want.meta["scene_seed"]
        assert got.meta["world_T_rig"] == want.meta["world_T_rig"]
        for k in want.images:
            np.testing.assert_array_equal(got.images[k].image, want.images[k].image)
            assert got.images[k].stamp_ns == want.images[k].stamp_ns
        for k in want.clouds:
            np.testing.assert_array_equal(got.clouds[k].points, want.clouds[k].points)
    assert ds[-1].index == 4
    assert len({ds.frames[i]["timestamp_ns"] for i in range(5)}) == 5  # unique across sequences
    with pytest.raises(IndexError):
        ds[5]
    assert sum(1 for _ in ds) == 5


def test_jpeg_round_trip_within_tolerance_and_jitter(tmp_path, rig):
    write_shards(tmp_path, rig, 5, 11, frames_per_shard=4, frames_per_scene=3, config=CFG, image_codec="jpeg",
                 jpeg_quality=95, jitter=JitterSpec(placement_m=0.1, angle_deg=2.0))
    ds = ShardDataset(tmp_path, cache_shards=1)
    assert len(ds.rigs) == 2  # one jittered rig per sequence
    assert ds.rig_of(0) == ds.rig_of(2) != ds.rig_of(3)
    assert ds.rig_of(0) != rig
    later = CFG.replace(start_time_ns=CFG.start_time_ns + SEQUENCE_SPACING_NS)
    want = [*simulate(ds.rig_of(0), 3, derive_seed(11, 0), CFG),
            *simulate(ds.rig_of(3), 2, derive_seed(11, 1), later)]
    for i in (0, 4, 1):  # jumps between shards exercise the one-shard cache
        got = ds[i]
        assert got.gt_rig == ds.rig_of(i)
        for k in want[i].images:
            diff = got.images[k].image.astype(int) - want[i].images[k].image
            assert np.abs(diff).mean() < 5.0 and abs(diff.mean()) < 1.0  # JPEG (4:2:0) on small noisy images
        np.testing.assert_array_equal(got.clouds["lidar_top"].points, want[i].clouds["lidar_top"].points)


def copy_of(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def edit_manifest(d: Path, fn) -> None:
    m = json.loads((d / MANIFEST).read_text())
    fn(m)
    (d / MANIFEST).write_text(json.dumps(m))


def test_truncated_shard(png_dir, tmp_path):
    d = copy_of(png_dir, tmp_path)
    p = d / "shard-00001.npz"
    p.write_bytes(p.read_bytes()[:1000])
    ds = ShardDataset(d)
    ds[0]  # other shards still read
    with pytest.raises(CorruptFileError, match="truncated"):
        ds[2]
    # Even when the manifest is made to agree, the archive itself is unreadable.
    edit_manifest(d, lambda m: m["shards"][1].update(bytes=1000))
    with pytest.raises(CorruptFileError, match="cannot read the archive"):
        ShardDataset(d, verify=False)[2]


def test_corrupted_bytes_fail_the_checksum(png_dir, tmp_path):
    d = copy_of(png_dir, tmp_path)
    p = d / "shard-00000.npz"
    b = bytearray(p.read_bytes())
    b[len(b) // 2] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(CorruptFileError, match="SHA-256"):
        ShardDataset(d)[0]


def test_empty_and_missing_shard(png_dir, tmp_path):
    d = copy_of(png_dir, tmp_path)
    (d / "shard-00002.npz").unlink()
    with pytest.raises(CorruptFileError, match="missing"):
        ShardDataset(d)[4]
    (d / "shard-00000.npz").write_bytes(b"")
    with pytest.raises(CorruptFileError):
        ShardDataset(d)[0]


def test_missing_array_inside_a_shard(png_dir, tmp_path, rig):
    d = copy_of(png_dir, tmp_path)
    p = d / "shard-00000.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files if k != "1/points/lidar_top"}
    bio = io.BytesIO()
    np.savez(bio, **arrays)
    p.write_bytes(bio.getvalue())
    edit_manifest(d, lambda m: m["shards"][0].update(bytes=p.stat().st_size))
    ds = ShardDataset(d, verify=False)
    ds[0]
    with pytest.raises(CorruptFileError, match="1/points/lidar_top"):
        ds[1]


def test_undecodable_image(png_dir, tmp_path):
    d = copy_of(png_dir, tmp_path)
    p = d / "shard-00000.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["0/image/cam_front"] = np.frombuffer(b"not a png at all", np.uint8)
    bio = io.BytesIO()
    np.savez(bio, **arrays)
    p.write_bytes(bio.getvalue())
    edit_manifest(d, lambda m: m["shards"][0].update(bytes=p.stat().st_size))
    with pytest.raises(CorruptFileError, match="0/image/cam_front"):
        ShardDataset(d, verify=False)[0]


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.pop("frames"), "missing key 'frames'"),
    (lambda m: m["frames"][3].update(shard=9), "shard 9"),
    (lambda m: m["frames"][3].update(slot=5), "slot 5"),
    (lambda m: m["frames"][0].pop("timestamp_ns"), "frames\\[0\\].*timestamp_ns"),
    (lambda m: m["frames"].pop(), "n_frames"),
    (lambda m: m["frames"][0].update(rig=3), "rig 3"),
    (lambda m: m["shards"][0].update(file="../evil.npz"), "plain file name"),
    (lambda m: m["rigs"][0].update(sensors=[]), "rigs"),
    (lambda m: m["shards"][0].update(frames="two"), "must be int"),
])
def test_broken_manifest_entries(png_dir, tmp_path, edit, match):
    d = copy_of(png_dir, tmp_path)
    edit_manifest(d, edit)
    with pytest.raises(CorruptFileError, match=match):
        ShardDataset(d)


def test_manifest_missing_unparseable_or_foreign(png_dir, tmp_path):
    with pytest.raises(NotFoundError):
        ShardDataset(tmp_path / "nope")
    d = copy_of(png_dir, tmp_path)
    (d / MANIFEST).write_text("{not json")
    with pytest.raises(CorruptFileError, match="not valid JSON"):
        ShardDataset(d)
    (d / MANIFEST).unlink()
    with pytest.raises(NotFoundError, match="did not finish"):
        ShardDataset(d)
    (d / MANIFEST).write_text(json.dumps({"format": "something-else", "version": 1}))
    with pytest.raises(UnsupportedFormatError):
        ShardDataset(d)
    (d / MANIFEST).write_text(json.dumps({"format": "calibbev-sim-shards", "version": 99}))
    with pytest.raises(UnsupportedFormatError, match="version"):
        ShardDataset(d)


def test_jitter_spec_refuses_what_jitter_rig_refuses():
    for field, bad in (("placement_m", -0.1), ("angle_deg", float("inf")), ("focal_frac", 0.5),
                       ("principal_frac", 0.25), ("principal_frac", float("nan"))):
        with pytest.raises(BadInputError, match=field):
            JitterSpec(**{field: bad})
    spec = JitterSpec(placement_m=0.1, jitter_lidars=False)
    assert spec.to_dict() == {"placement_m": 0.1, "angle_deg": 1.0, "focal_frac": 0.03, "principal_frac": 0.02,
                              "jitter_lidars": False}  # the manifest's "jitter" and jitter_rig's keyword arguments
    assert JitterSpec(**spec.to_dict()) == spec and hash(spec) == hash(JitterSpec(**spec.to_dict()))

