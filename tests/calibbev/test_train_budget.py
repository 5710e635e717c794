"""The trainer's wall-clock budget (``--time-budget``): each stage's share, the cut, what a cut run leaves behind."""

from __future__ import annotations

import json
import time

import pytest

from calibbev.cli import main
from calibbev.errors import BadInputError
from calibbev.model.checkpoint import load_checkpoint
from calibbev.train import Trainer
from calibbev.train_config import get_train_config
from tests.conftest import TINY_MODEL

TINY = {
    **TINY_MODEL,
    "batch_size": 2, "val_every": 10_000, "ckpt_every": 10_000, "val_frames": 1, "log_every": 5,
    "synthetic.train_frames": 3, "synthetic.val_frames": 1, "synthetic.frames_per_scene": 3,
}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("budget") / "cache"


def _cfg(tiny_rig_path, cache, **over):
    return get_train_config("lite", {**TINY, "data": f"synthetic:{tiny_rig_path}", "protocol": "sixdof",
                                     "synthetic.cache_dir": str(cache), **over})


def _records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_budget_must_be_positive(tiny_rig_path, cache, tmp_path):
    with pytest.raises(BadInputError, match="time budget"):
        Trainer(_cfg(tiny_rig_path, cache), tmp_path / "run", progress=False, log=lambda m: None, time_budget_s=0)


@pytest.mark.slow
def test_each_stage_gets_its_share_of_the_time_left(tiny_rig_path, cache, tmp_path, monkeypatch):
    """A clock that ticks one second per reading. The creation reads 0: deadline 12. Stage 1 reads 1 and gets 2/3
    of the 11 s left (its 200 steps of the 300 left), until 8.33; step n reads n + 1, so step 8 (reading 9) is its
    last. Stage 2 reads 10 and gets all that is left, until 12: step 2 (reading 12) is its last."""
    ticks = iter(range(10_000))
    monkeypatch.setattr(Trainer, "clock", staticmethod(lambda: float(next(ticks))))
    run = tmp_path / "run"
    cfg = _cfg(tiny_rig_path, cache, **{"implicit.steps": 200, "explicit.steps": 100})
    Trainer(cfg, run, progress=False, log=lambda m: None, time_budget_s=12).run()
    events = [r for r in _records(run) if r.get("event") == "time_budget"]
    assert [(e["stage"], e["step"], e["planned_steps"]) for e in events] == [("implicit", 8, 200),
                                                                           ("explicit", 2, 100)]
    # a cut stage is finished as if it had run its steps: final weights, validated, logged at the last step
    for stage, step in (("implicit", 8), ("explicit", 2)):
        blob = load_checkpoint(run / f"{stage}.pt")
        assert (blob["stage"], blob["step"], blob["stage_done"]) == (stage, step, True)
        assert any(r.get("stage") == stage and r["step"] == step and "loss/total" in r for r in _records(run))
        assert any(r.get("stage") == stage and r["step"] == step and any(k.startswith("val/") for k in r)
                   for r in _records(run))
    final = load_checkpoint(run / "model.pt")
    assert (final["stage"], final["step"]) == ("explicit", 2)


@pytest.mark.slow
def test_no_budget_runs_every_step(tiny_rig_path, cache, tmp_path, monkeypatch):
    """Without a budget the clock is never read and the planned steps all run."""
    def no_clock():
        raise AssertionError("the budget's clock was read without a budget")

    monkeypatch.setattr(Trainer, "clock", staticmethod(no_clock))
    run = tmp_path / "run"
    Trainer(_cfg(tiny_rig_path, cache, **{"implicit.steps": 3, "explicit.steps": 2}), run, progress=False,
            log=lambda m: None).run()
    assert not [r for r in _records(run) if r.get("event")]
    assert load_checkpoint(run / "model.pt")["step"] == 2


@pytest.mark.slow
def test_cli_time_budget_bounds_a_long_schedule(tiny_rig_path, cache, tmp_path, capsys):
    """``calibbev train --time-budget``: 100k planned steps end within the budget (plus the last validation and
    checkpoint), with both stages trained and the cut in the log and in metrics.jsonl."""
    run = tmp_path / "run"
    # frames rendered beforehand, so that the budget is spent on steps
    from calibbev.data.specs import open_frames

    cfg = _cfg(tiny_rig_path, cache)
    open_frames(cfg.data, "train", synthetic=cfg.synthetic)
    open_frames(cfg.data, "val", synthetic=cfg.synthetic)
    sets = [a for k, v in {**TINY, "synthetic.cache_dir": str(cache), "implicit.steps": 60_000,
                           "explicit.steps": 40_000}.items()
            for a in ("--set", f"{k}={json.dumps(v) if isinstance(v, list) else v}")]
    t0 = time.monotonic()
    rc = main(["train", "--data", f"synthetic:{tiny_rig_path}", "--protocol", "sixdof", "--out", str(run),
               "--device", "cpu", "--no-progress", "--time-budget", "6", *sets])
    took = time.monotonic() - t0
    assert rc == 0
    assert took < 6 + 20, took  # model build, last validations and checkpoints come after the budget
    events = {r["stage"]: r for r in _records(run) if r.get("event") == "time_budget"}
    assert set(events) == {"implicit", "explicit"}
    assert 1 <= events["implicit"]["step"] < 60_000 and 1 <= events["explicit"]["step"] < 40_000
    assert "time budget: implicit stops at step" in capsys.readouterr().out
    assert load_checkpoint(run / "model.pt")["stage"] == "explicit"
