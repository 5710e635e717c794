"""Sim + real training draws (calibbev.data.mixture), the crop shared by training and inference, and real frames as
labelled samples."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.data.frame import Frame
from calibbev.data.mixture import SOURCE_KEY, MixedFrames, real_draws
from calibbev.data.preprocess import CROP_PRESETS, crop_for_image, spec_for_size
from calibbev.errors import BadInputError
from calibbev.rig import Rig
from calibbev.train_config import get_train_config
from tests.conftest import RIGS, TINY_MODEL


class _Frames:
    """Frames that say which set and index they are (``meta['id']``)."""

    def __init__(self, name: str, n: int, rig: Rig | None) -> None:
        self.name, self.n, self.rig = name, n, rig

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < self.n:
            raise IndexError(i)
        return Frame(timestamp_ns=i, images={}, clouds={}, gt_rig=self.rig, index=i, meta={"id": (self.name, i)})


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig.load(RIGS / "synthetic_surround6.json")


def test_real_draws_is_the_share_of_the_epoch():
    for n_base, n_real, share in ((300, 40, 0.25), (2000, 40, 0.5), (960, 9, 0.1)):
        m = real_draws(n_base, n_real, share)
        assert abs(m / (n_base + m) - share) <= 1 / (n_base + m)  # the share, to one draw
    assert real_draws(10, 40, 0.25) == 40  # every real frame at least once
    for share in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(BadInputError, match="share"):
            real_draws(100, 10, share)
    with pytest.raises(BadInputError, match="real frames"):
        real_draws(100, 0, 0.3)


def test_mixed_frames_cycle_every_real_frame_alike(rig):
    base, a, b = _Frames("sim", 30, rig), _Frames("a", 4, rig), _Frames("b", 3, rig)
    mix = MixedFrames(base, [a, b], share=0.4)
    assert len(mix) == 30 + 20  # 0.4 / 0.6 * 30
    ids = [mix[i].meta["id"] for i in range(len(mix))]
    assert ids[:30] == [("sim", i) for i in range(30)]
    real = ids[30:]
    assert real[:7] == [("a", 0), ("a", 1), ("a", 2), ("a", 3), ("b", 0), ("b", 1), ("b", 2)]
    counts = Counter(real)
    assert set(counts) == {("a", i) for i in range(4)} | {("b", i) for i in range(3)}
    assert max(counts.values()) - min(counts.values()) <= 1  # every real frame drawn as often as any other
    assert [mix[i].meta[SOURCE_KEY] for i in (0, 29, 30, 33, 34, 36)] == ["base", "base", 0, 0, 1, 1]
    for i in (-1, len(mix)):
        with pytest.raises(IndexError):
            mix[i]


def test_mixed_frames_refuse_unlabelled_real_frames(rig):
    with pytest.raises(BadInputError, match="at least one real set"):
        MixedFrames(_Frames("sim", 3, rig), [], 0.3)
    mix = MixedFrames(_Frames("sim", 3, rig), [_Frames("x", 2, None)], 0.3)
    with pytest.raises(BadInputError, match="no calibration"):
        mix[3]


def test_real_data_config_is_validated():
    cfg = get_train_config("lite", {"real_data": ["kitti_raw:/some/drive"], "real_share": 0.3})
    assert cfg.real_data == ["kitti_raw:/some/drive"] and cfg.real_share == 0.3
    for bad, match in ((["synthetic"], "real sets"), (["nowhere:/x"], "unknown data source")):
        with pytest.raises(ValueError, match=match):
            get_train_config("lite", {"real_data": bad})
    for share in (0.0, 1.0):
        with pytest.raises(ValueError, match="real_share"):
            get_train_config("lite", {"real_share": share})


def test_crop_for_image_takes_the_preset_only_where_it_fits():
    syn = CROP_PRESETS["synthetic"]  # scale 0.5, 160 x 320 out
    assert crop_for_image("synthetic", (160, 320), 640, 320) == syn
    assert crop_for_image("synthetic", (160, 320), 1242, 375) == syn  # 621 x 187 covers 320 x 160
    # too small for the preset at its scale: the size-derived crop, which covers the output
    small = crop_for_image("synthetic", (160, 320), 500, 300)
    assert small == spec_for_size(500, 300, out=(160, 320)) and small != syn
    assert round(500 * small.scale) >= 320 and round((300 - small.top) * small.scale) >= 160
    # another input size than the preset's, or no preset: derived from the size
    assert crop_for_image("kitti", (160, 320), 1242, 375) == spec_for_size(1242, 375, out=(160, 320))
    assert crop_for_image(None, (160, 320), 1600, 900) == spec_for_size(1600, 900, out=(160, 320))


def test_training_crops_real_frames_as_inference_will(rig):
    from calibbev.engine.inference import LoadedModel
    from calibbev.model.calibbev import CalibBEV
    from calibbev.samples import crop_for

    cfg = get_train_config("lite", {**TINY_MODEL, "real_data": ["kitti_raw:/d"]})
    model = LoadedModel.wrap(CalibBEV(cfg.model))
    model.crop = "synthetic"  # what load_model sets from the checkpoint's data kind
    from calibbev.data.frame import CameraImage

    for w, h in ((640, 320), (1242, 375), (1920, 1080), (300, 200)):
        frame = Frame(timestamp_ns=0, images={"c": CameraImage(np.zeros((h, w, 3), np.uint8), 0)}, clouds={},
                      gt_rig=rig, index=0)
        assert crop_for(cfg, frame) == model.crop_spec(w, h), (w, h)


def test_a_real_frame_is_a_labelled_sample(real_data):
    """A KITTI raw frame with its calibration: the sample's target moves the perturbed input points back onto the
    points where the dataset's calibration puts them."""
    from calibbev.data.specs import open_frames
    from calibbev.samples import build_sample, sample_rng

    frames = open_frames(f"kitti_raw:{real_data / 'kitti_raw_2011_09_26_seq'}", "train")
    frame = frames[5]
    truth_rig = frame.gt_rig
    lid = truth_rig.lidars[0].id
    cfg = get_train_config("lite", {**TINY_MODEL, "camera_dropout": 0.0})
    s = build_sample(frame, cfg, "sixdof", sample_rng(0, 0, 5), mode="random")
    xyz_vol = g.transform_points(s.vol_T_rig, s.points[:, :3].astype(np.float64))
    corrected = g.transform_points(g.se3_inverse(s.vol_T_rig), g.transform_points(s.delta_gt_vol, xyz_vol))
    truth = g.transform_points(truth_rig.base_T(lid), frame.clouds[lid].points[:, :3].astype(np.float64))
    # nearest true point of each corrected point (chunks keep the distance matrix small)
    worst = 0.0
    for k in range(0, len(corrected), 64):
        c = corrected[k:k + 64]
        d2 = (c ** 2).sum(1)[:, None] - 2 * c @ truth.T + (truth ** 2).sum(1)[None]
        worst = max(worst, float(np.sqrt(np.clip(d2.min(axis=1), 0, None)).max()))
    assert worst < 5e-3
    assert np.abs(s.points[:, :3] - corrected).max() > 0.05  # the input really is perturbed


@pytest.mark.slow
def test_train_mixes_a_real_set_into_the_draws(real_data, tmp_path, tiny_rig_path):
    """``calibbev train --real-data`` records the real set in the run's config and trains on both sources."""
    from calibbev.cli import main
    from calibbev.train import Trainer

    drive = real_data / "kitti_raw_2011_09_26_seq"
    sets = [f"--set={k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in {
        **TINY_MODEL, "batch_size": 2, "implicit.steps": 1, "explicit.steps": 1, "val_every": 100,
        "val_frames": 2, "synthetic.train_frames": 4, "synthetic.val_frames": 2, "synthetic.frames_per_scene": 2,
        "synthetic.cache_dir": str(tmp_path / "cache")}.items()]
    out = tmp_path / "run"
    assert main(["train", "--data", f"synthetic:{tiny_rig_path}", "--protocol", "sixdof", "--out", str(out),
                 "--real-data", f"kitti_raw:{drive}", "--real-share", "0.5", "--no-progress", *sets]) == 0
    cfg_saved = json.loads((out / "config.json").read_text())
    assert cfg_saved["real_data"] == [f"kitti_raw:{drive}"] and cfg_saved["real_share"] == 0.5
    assert (out / "model.pt").is_file()
    # the trainer's draws: the 4 simulator frames, then the 40 KITTI raw frames (at least every one once)
    cfg = get_train_config("lite", {**cfg_saved, "preset": "lite"})
    frames = Trainer(cfg, tmp_path / "again", progress=False, log=lambda _m: None).train_frames()
    assert (frames.n_base, frames.n_real) == (4, 40)
    kinds = {frames[i].meta[SOURCE_KEY] for i in (0, 3, 4, 43)}
    assert kinds == {"base", 0}
    assert frames[4].gt_rig.lidars[0].id == frames[43].gt_rig.lidars[0].id
