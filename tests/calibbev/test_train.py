"""Training and evaluation: stage parameter groups, bit-identical resume, config mismatch, torchrun, evaluate CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from calibbev.cli import main
from calibbev.errors import BadInputError, ConfigMismatchError
from calibbev.model.checkpoint import load_checkpoint
from calibbev.train import Trainer, train
from calibbev.train_config import TRAIN_PRESETS, TrainConfig, config_differences, flat_config, get_train_config
from tests.conftest import TINY_MODEL

REPO = Path(__file__).resolve().parents[2]

TINY = {
    **TINY_MODEL,
    "batch_size": 2, "implicit.steps": 4, "implicit.lr_halve_every": 2, "explicit.steps": 2,
    "ckpt_every": 2, "val_every": 100, "val_frames": 2, "log_every": 1,
    "synthetic.train_frames": 6, "synthetic.val_frames": 2, "synthetic.frames_per_scene": 3,
}


@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory, tiny_rig_path):
    """The tiny 6-camera rig (256x128 images) and a shared cache of rendered frames."""
    return tiny_rig_path, tmp_path_factory.mktemp("train") / "cache"


def tiny_cfg(tiny_setup, **over):
    rig_path, cache = tiny_setup
    return get_train_config("lite", {**TINY, "data": f"synthetic:{rig_path}", "protocol": "sixdof",
                                     "synthetic.cache_dir": str(cache), **over})


def _params(model):
    return {k: v.detach().clone() for k, v in model.named_parameters()}


@pytest.mark.slow
def test_one_step_changes_only_the_trained_stage(tiny_setup, tmp_path):
    for stage, changed_prefixes in (("implicit", ("image_encoder", "point_encoder", "fusion", "implicit",
                                                  "clip_logit_scale")), ("explicit", ("explicit",))):
        cfg = tiny_cfg(tiny_setup, **{f"{stage}.steps": 1})
        tr = Trainer(cfg, tmp_path / stage, stages=(stage,), progress=False, log=lambda m: None)
        before = _params(tr.model)
        tr.run()
        after = _params(tr.model)
        for name, v in before.items():
            moved = not torch.equal(v, after[name])
            if name.startswith(changed_prefixes):
                continue
            assert not moved, f"{stage}: {name} changed"
        assert any(not torch.equal(before[n], after[n]) for n in before if n.startswith(changed_prefixes))
        trained = [n for n in before if n.startswith(changed_prefixes) and not torch.equal(before[n], after[n])]
        assert len(trained) > 0.5 * sum(1 for n in before if n.startswith(changed_prefixes)), stage


@pytest.mark.slow
def test_resume_continues_bit_identically(tiny_setup, tmp_path):
    cfg = tiny_cfg(tiny_setup)
    full = tmp_path / "full"
    train(cfg, full, stage="implicit", progress=False)
    # the same run stopped after its step-2 checkpoint and resumed
    part = tmp_path / "part"
    part.mkdir()
    shutil.copytree(full / "checkpoints", part / "checkpoints")
    shutil.copy(full / "checkpoints" / "implicit-step0000002.pt", part / "checkpoints" / "last.pt")
    train(cfg, part, stage="implicit", resume=True, progress=False)
    a, b = load_checkpoint(full / "implicit.pt"), load_checkpoint(part / "implicit.pt")
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    # and the logged losses of steps 3-4 agree exactly
    def losses(run):
        recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        return {r["step"]: r["loss/total"] for r in recs if "loss/total" in r and r["step"] > 2}
    assert losses(full) == losses(part)
    # the wall time carries over the resume: the first step after it is logged later than the checkpoint was taken
    ckpt_elapsed = load_checkpoint(full / "checkpoints" / "implicit-step0000002.pt")["elapsed_s"]
    recs = [json.loads(line) for line in (part / "metrics.jsonl").read_text().splitlines()]
    assert ckpt_elapsed > 0 and min(r["time_s"] for r in recs if "time_s" in r) >= ckpt_elapsed


@pytest.mark.slow
def test_resume_refuses_a_different_config(tiny_setup, tmp_path):
    cfg = tiny_cfg(tiny_setup, **{"implicit.steps": 2})
    train(cfg, tmp_path / "run", stage="implicit", progress=False)
    other = tiny_cfg(tiny_setup, **{"implicit.steps": 2, "implicit.lr": 1e-2})
    with pytest.raises(ConfigMismatchError, match=r"implicit\.lr"):
        train(other, tmp_path / "run", stage="implicit", resume=True, progress=False)
    with pytest.raises(ConfigMismatchError, match="--resume"):
        train(cfg, tmp_path / "run", stage="implicit", progress=False)
    # bookkeeping fields may change
    ok = tiny_cfg(tiny_setup, **{"implicit.steps": 2, "log_every": 5})
    train(ok, tmp_path / "run", stage="explicit", resume=True, progress=False)
    assert load_checkpoint(tmp_path / "run" / "model.pt")["stage"] == "explicit"


def test_resume_accepts_a_run_from_before_a_field_existed(tiny_setup, tmp_path):
    """A run whose stored config lacks a field added since (real_data, real_share) has that field's default: it
    resumes; the same run with another value of the field does not."""
    cfg = tiny_cfg(tiny_setup, **{"implicit.steps": 2})
    train(cfg, tmp_path / "run", stage="implicit", progress=False)
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    blob = torch.load(last, weights_only=False)
    for key in ("real_data", "real_share"):
        del blob["config"][key]
    torch.save(blob, last)
    with pytest.raises(ConfigMismatchError, match="real_share"):
        train(tiny_cfg(tiny_setup, **{"implicit.steps": 2, "real_share": 0.5}), tmp_path / "run", stage="explicit",
              resume=True, progress=False)
    train(cfg, tmp_path / "run", stage="explicit", resume=True, progress=False)
    assert load_checkpoint(tmp_path / "run" / "model.pt")["stage"] == "explicit"


@pytest.mark.slow
def test_resume_may_cut_a_stage_but_not_below_the_steps_run(tiny_setup, tmp_path):
    long = tiny_cfg(tiny_setup, **{"implicit.steps": 6})
    full = tmp_path / "full"
    train(long, full, stage="implicit", progress=False)
    part = tmp_path / "part"
    (part / "checkpoints").mkdir(parents=True)
    shutil.copy(full / "checkpoints" / "implicit-step0000002.pt", part / "checkpoints" / "last.pt")
    with pytest.raises(ConfigMismatchError, match="not below the steps already run"):
        train(tiny_cfg(tiny_setup, **{"implicit.steps": 2}), part, stage="implicit", resume=True, progress=False)
    # the learning-rate schedule depends on the step alone: cut to 4, the result is step 4 of the 6-step run
    train(tiny_cfg(tiny_setup, **{"implicit.steps": 4}), part, stage="implicit", resume=True, progress=False)
    a = load_checkpoint(full / "checkpoints" / "implicit-step0000004.pt")
    b = load_checkpoint(part / "implicit.pt")
    assert b["step"] == 4 and b["stage_done"]
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


@pytest.mark.slow
def test_model_export_writes_half_weights_that_load(tiny_setup, tmp_path, capsys):
    cfg = tiny_cfg(tiny_setup, **{"implicit.steps": 2, "explicit.steps": 1})
    model_path = train(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "shipped.pt"
    assert main(["model-export", str(model_path), "--out", str(out)]) == 0
    assert "stage explicit step 1" in capsys.readouterr().out
    src, dst = load_checkpoint(model_path), load_checkpoint(out)
    assert dst["optimizer"] is None and dst["rng"] is None and dst["config"] == src["config"]
    for k, v in src["model"].items():
        w = dst["model"][k]
        if v.is_floating_point():
            assert w.dtype == torch.float16, k
            torch.testing.assert_close(w.float(), v, rtol=1e-3, atol=1e-4)  # fp16 rounding, nothing else
        else:
            assert torch.equal(w, v), k
    # a model built from the exported file has the trained weights (to fp16 precision)
    from calibbev.model.checkpoint import model_from_checkpoint

    m = model_from_checkpoint(dst)
    for k, v in m.state_dict().items():
        torch.testing.assert_close(v, src["model"][k].to(v.dtype), rtol=1e-3, atol=1e-4)
    # refinement iterations: step 0 is the coarse estimate and step 1 the two-stage network's final one
    from calibbev.engine import InferenceSettings
    from calibbev.evaluate import evaluation_samples, predict, predict_iterations

    rig_path, _ = tiny_setup
    # the checkpoint names its training cache folder; evaluation renders its frames where it is told instead
    lm, samples, meta = evaluation_samples(out, f"synthetic:{rig_path}", "drift", 3, cache_dir=tmp_path / "eval",
                                           runtime=InferenceSettings(precision="fp32", batch_size=2))
    assert any(p.is_file() for p in (tmp_path / "eval").rglob("*"))
    # evaluation runs the model as the engine loads it: BatchNorm folded into the convolutions, fp32 as asked
    assert not any(isinstance(mod, torch.nn.BatchNorm2d) for mod in lm.model.modules())
    assert (lm.precision, lm.batch_size, meta["stage"]) == ("fp32", 2, "explicit")
    steps = predict_iterations(lm, samples, 2, tol_deg=0.0, tol_m=0.0)
    ref = predict(lm, samples)
    assert steps.shape == (3, 3, 4, 4)
    np.testing.assert_allclose(steps[0], ref["coarse"], atol=1e-5)
    np.testing.assert_allclose(steps[1], ref["final"], atol=1e-5)
    assert not np.allclose(steps[2], steps[1], atol=1e-9)  # a second step moves the estimate again
    # broken inputs: a truncated checkpoint and a missing one
    broken = tmp_path / "broken.pt"
    broken.write_bytes(out.read_bytes()[:1000])
    assert main(["model-export", str(broken), "--out", str(tmp_path / "x.pt")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
    assert main(["model-export", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x.pt")]) == 2


def test_bad_train_configs():
    with pytest.raises(BadInputError, match="unknown protocol"):
        get_train_config("lite", {"protocol": "spin"})
    with pytest.raises(BadInputError, match="unknown config field"):
        get_train_config("lite", {"model.points.nope": 3})
    with pytest.raises(BadInputError, match="unknown data source"):
        get_train_config("lite", {"data": "imagenet:/x"})
    with pytest.raises(BadInputError, match=r"model\.points\.k"):  # a bad --set value names the field
        get_train_config("lite", {"model.points.k": "many"})
    with pytest.raises(BadInputError, match=r"implicit\.lr"):
        get_train_config("lite", {"implicit.lr": "fast"})
    with pytest.raises(BadInputError, match=r"val_data: .*needs a path"):
        get_train_config("lite", {"val_data": "kitti"})
    assert get_train_config("lite", {"val_data": "null"}).val_data is None
    with pytest.raises(BadInputError, match="unknown training preset"):
        get_train_config("huge")
    cfg = get_train_config("lite")
    with pytest.raises(BadInputError, match="unknown protocol"):
        cfg.protocol = "spin"  # assignment is validated too
    with pytest.raises(BadInputError, match=r"synthetic\.val_frames|val_frames"):
        cfg.synthetic.val_frames = "all"
    assert cfg.protocol == "mix" and cfg.synthetic.val_frames == 200
    cfg.data, cfg.synthetic.val_frames = "kitti:/data/kitti", 7  # what evaluation does to a checkpoint's config
    assert (cfg.data, cfg.synthetic.val_frames) == ("kitti:/data/kitti", 7)


@pytest.mark.parametrize("preset", list(TRAIN_PRESETS))
def test_train_presets_round_trip_and_apply_their_schedule(preset):
    cfg = get_train_config(preset)
    spec = TRAIN_PRESETS[preset]
    assert cfg.preset == cfg.model.preset == preset and cfg.batch_size == spec["batch_size"]
    for stage in ("implicit", "explicit"):
        for k, v in spec[stage].items():
            assert getattr(getattr(cfg, stage), k) == v, (stage, k)
    assert cfg.explicit.warmup_steps == 200  # nested preset values merge into the stage, they do not replace it
    d = json.loads(json.dumps(cfg.to_dict()))
    assert TrainConfig.from_dict(d) == cfg
    assert config_differences(d, cfg.to_dict(), ignore=set()) == []
    other = cfg.with_overrides({"implicit.steps": 5, "seed": 3, "model.points.k": 8})
    assert cfg.implicit.steps == spec["implicit"]["steps"]  # with_overrides returns a new config
    assert config_differences(cfg.to_dict(), other.to_dict()) == ["model.points.k", "seed"]  # steps: resume-safe
    assert flat_config(other.to_dict())["model.points.k"] == 8


def test_set_and_config_file_overrides_combine(tmp_path):
    from calibbev.config_model import load_config_file, parse_set_args

    f = tmp_path / "over.yaml"
    f.write_text("implicit:\n  steps: 7\nmodel:\n  points:\n    k: 4\nsynthetic.workers: 3\n")
    over = {**load_config_file(f), **parse_set_args(["model.points.centroids=[64,16]", "crop=none", "seed=5"])}
    cfg = get_train_config("lite", over)
    assert (cfg.implicit.steps, cfg.implicit.lr) == (7, TRAIN_PRESETS["lite"]["implicit"]["lr"])
    assert (cfg.model.points.k, cfg.model.points.centroids, cfg.synthetic.workers) == (4, (64, 16), 3)
    assert cfg.crop is None and cfg.seed == 5


@pytest.mark.slow
def test_evaluate_cli_prints_table_and_json(tiny_setup, tmp_path, capsys):
    cfg = tiny_cfg(tiny_setup, **{"implicit.steps": 2, "explicit.steps": 1})
    model = train(cfg, tmp_path / "run", progress=False)
    rig_path, cache = tiny_setup
    args = ["evaluate", "--checkpoint", str(model), "--data", f"synthetic:{rig_path}", "--protocol", "drift",
            "--frames", "3", "--cache-dir", str(cache), "--histogram", str(tmp_path / "h.png")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "| final |" in out and "RRE (°)" in out
    assert main([*args, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("rte_mean", "rte_std", "rre_mean", "rre_std", "accuracy", "n"):
        assert key in res and key in res["coarse"]
    assert res["n"] == 3 and 0 <= res["accuracy"] <= 100
    assert (tmp_path / "h.png").stat().st_size > 1000
    # without --histogram nothing is written, least of all beside the checkpoint; with --out it goes beside the JSON
    before = set(model.parent.iterdir())
    assert main([*args[:-2], "--out", str(tmp_path / "eval" / "res.json")]) == 0
    assert set(model.parent.iterdir()) == before
    assert not list((tmp_path / "eval").glob("*.png"))
    assert json.loads((tmp_path / "eval" / "res.json").read_text())["n"] == 3
    assert main([*args[:-2], "--out", str(tmp_path / "eval" / "res.json"), "--histogram"]) == 0
    assert (tmp_path / "eval" / f"{model.stem}-drift-errors.png").stat().st_size > 1000
    assert set(model.parent.iterdir()) == before
    # drift perturbations are small: the initial error is bounded by the protocol (3° per axis, 0.2 m per axis)
    assert res["initial"]["rte_mean"] < 0.2 * 3**0.5 + 1e-6


@pytest.mark.slow
def test_torchrun_two_processes_gloo(tiny_setup, tmp_path):
    rig_path, cache = tiny_setup
    cfg_file = tmp_path / "cfg.json"
    over = {**TINY, "implicit.steps": 2, "explicit.steps": 1, "synthetic.cache_dir": str(cache)}
    cfg_file.write_text(json.dumps(over))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone", "-m", "calibbev",
           "train", "--data", f"synthetic:{rig_path}", "--protocol", "drift", "--config", str(cfg_file), "--out",
           str(tmp_path / "ddp"), "--device", "cpu", "--no-progress"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    blob = load_checkpoint(tmp_path / "ddp" / "model.pt")
    assert blob["stage"] == "explicit" and blob["stage_done"]
    assert blob["position"] == 1 * 2 * 2  # one explicit step x batch 2 x 2 processes


def test_training_sample_target_moves_points_back_to_the_truth(tiny_setup):
    from calibbev import geometry as g
    from calibbev.rig import Rig
    from calibbev.samples import build_sample, sample_rng
    from calibbev.sim.simulate import simulate

    rig_path, _ = tiny_setup
    rig = Rig.load(rig_path)
    frame = next(iter(simulate(rig, 1, seed=3)))
    cfg = tiny_cfg(tiny_setup, camera_dropout=0.0)
    for protocol in ("drift", "sixdof", "planar360"):
        s = build_sample(frame, cfg, protocol, sample_rng(0, 0, 1), mode="random")
        # the network's input points, corrected by the target, are the sweep's points where the rig puts them
        xyz_vol = g.transform_points(s.vol_T_rig, s.points[:, :3].astype(np.float64))
        corrected_rig = g.transform_points(g.se3_inverse(s.vol_T_rig), g.transform_points(s.delta_gt_vol, xyz_vol))
        sweep = frame.clouds["lidar_top"].points
        truth = g.transform_points(rig.base_T("lidar_top"), sweep[:, :3].astype(np.float64))
        # every corrected point is one of the true points (the sample draws a subset), to float32 precision
        d2 = ((corrected_rig ** 2).sum(1)[:, None] - 2 * corrected_rig @ truth.T + (truth ** 2).sum(1)[None])
        assert np.sqrt(np.clip(d2.min(axis=1), 0, None)).max() < 2e-3, protocol
        # and the uncorrected input is displaced by the protocol's perturbation
        assert np.abs(s.points[:, :3] - corrected_rig).max() > 0.01


def test_curriculum_keeps_planar360_out_of_the_first_steps(tiny_setup):
    from calibbev.train import TrainingSamples

    cfg = tiny_cfg(tiny_setup, protocol="mix", curriculum_steps=3, camera_dropout=0.0)

    class Frames:  # the perturbation is what matters: reuse one frame
        def __init__(self):
            from calibbev.rig import Rig
            from calibbev.sim.simulate import simulate

            rig = Rig.load(tiny_setup[0])
            self.frame = next(iter(simulate(rig, 1, seed=3)))
            self.rig = rig

        def __len__(self):
            return 40

        def __getitem__(self, i):
            return self.frame

    data = TrainingSamples(Frames(), cfg)
    early = [data[(0, i, i)] for i in range(12)]  # positions 0..11 = steps 0..5 at batch 2
    # sixdof/drift translations are at most 1.5·√3 ≈ 2.6 m long; planar360 ones reach 14 m
    big = [np.linalg.norm(s.delta_gt_vol[:3, 3]) > 2.6 for s in early]
    assert not any(big[: 3 * cfg.batch_size])  # no planar360 during the curriculum
    later = [data[(0, i, 100 + i)] for i in range(30)]
    assert any(np.linalg.norm(s.delta_gt_vol[:3, 3]) > 2.6 for s in later)
