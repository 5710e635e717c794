"""Checkpoint I/O (calibbev.model.checkpoint): round trip, broken and hostile files."""

from __future__ import annotations

import pytest
import torch

from calibbev.errors import BadInputError, NotFoundError
from calibbev.model.calibbev import CalibBEV
from calibbev.model.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    config_from_checkpoint,
    export_weights,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
)
from calibbev.train_config import TrainConfig, flat_config, get_train_config
from calibbev.weights import default_checkpoint


class _RunsOnLoad:
    """Unpickling this would call ``print`` (any callable would do): a checkpoint must never get that far."""

    def __reduce__(self):
        return (print, ("code ran while loading a checkpoint",))


@pytest.fixture(scope="module")
def tiny():
    cfg = get_train_config("lite", {"model.image.depth": 18, "model.image.width": 8, "model.channels": 8,
                                    "model.points.num_points": 256, "model.points.centroids": [32, 8],
                                    "model.volume.size": [16, 2, 16], "model.bev.decoder_width": 8})
    torch.manual_seed(0)
    return cfg, CalibBEV(cfg.model).eval()


def test_round_trip_and_export(tmp_path, tiny):
    cfg, model = tiny
    p = tmp_path / "m.pt"
    save_checkpoint(p, cfg=cfg, model=model, stage="implicit", step=3, done=False, optimizer=None, scheduler=None,
                    position=12)
    blob = load_checkpoint(p)
    assert (blob["stage"], blob["step"], blob["position"]) == ("implicit", 3, 12)
    assert config_from_checkpoint(blob) == cfg
    again = model_from_checkpoint(blob)
    for (k, a), b in zip(model.state_dict().items(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    info = export_weights(p, tmp_path / "w.pt")
    w = load_checkpoint(tmp_path / "w.pt")
    assert info["half"] and w["optimizer"] is None and w["rng"] is None
    floats = [v for v in w["model"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert (tmp_path / "w.pt").stat().st_size < p.stat().st_size


def test_the_shipped_checkpoint_config_loads_equal():
    """The shipped weights were written from the old dataclass config (``asdict``, tuples as lists): it must still
    load, field for field, into the same config."""
    blob = load_checkpoint(default_checkpoint())
    cfg = config_from_checkpoint(blob)
    assert isinstance(cfg, TrainConfig)
    stored, loaded = flat_config(blob["config"]), flat_config(cfg.to_dict())  # dotted keys, nested configs too
    assert {k: loaded[k] for k in stored} == stored  # nothing dropped or changed
    # and nothing added but the fields that came after it, at their defaults
    defaults = flat_config(TrainConfig().to_dict())
    later = {"real_data", "real_share", "synthetic.domain_randomisation"}
    assert {k: loaded[k] for k in set(loaded) - set(stored)} == {k: defaults[k] for k in later}
    assert cfg == TrainConfig.from_dict(blob["config"])
    assert cfg.model.image_size == tuple(blob["config"]["model"]["image_size"])
    assert cfg.model.points.centroids == tuple(blob["config"]["model"]["points"]["centroids"])
    assert cfg.model == get_train_config("lite").model  # the shipped model is the lite preset


def test_older_checkpoint_configs_fill_missing_fields_with_the_defaults():
    blob = load_checkpoint(default_checkpoint())
    old = {k: v for k, v in blob["config"].items() if k != "curriculum_steps"}  # a field added later
    old["explicit"] = {k: v for k, v in old["explicit"].items() if k != "steps"}
    old["model"] = {**old["model"], "points": {"k": 8}}
    cfg = config_from_checkpoint({**blob, "config": old})
    default = TrainConfig()
    assert cfg.curriculum_steps == default.curriculum_steps
    assert cfg.explicit.steps == default.explicit.steps == 1000  # TrainConfig's stage-2 default, not StageConfig's
    assert cfg.explicit.lr_halve_every == blob["config"]["explicit"]["lr_halve_every"]
    assert cfg.model.points.k == 8 and cfg.model.points.num_points == default.model.points.num_points
    with pytest.raises(BadInputError, match="unknown config field 'nope'"):
        config_from_checkpoint({**blob, "config": {**blob["config"], "model": {**old["model"], "nope": 1}}})
    with pytest.raises(BadInputError, match="batch_size"):
        config_from_checkpoint({**blob, "config": {**blob["config"], "batch_size": "four"}})
    with pytest.raises(BadInputError, match="no training config"):
        config_from_checkpoint({k: v for k, v in blob.items() if k != "config"})


def test_broken_and_foreign_files_are_refused(tmp_path):
    with pytest.raises(NotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(BadInputError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(BadInputError, match="not a calibbev checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION + 1}, tmp_path / "new.pt")
    with pytest.raises(BadInputError, match="version"):
        load_checkpoint(tmp_path / "new.pt")
    good = tmp_path / "trunc.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "x": torch.zeros(1000)}, good)
    good.write_bytes(good.read_bytes()[:300])
    with pytest.raises(BadInputError, match="not a readable checkpoint"):
        load_checkpoint(good)


def test_a_checkpoint_that_would_run_code_is_refused(tmp_path, capsys):
    p = tmp_path / "evil.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "payload": _RunsOnLoad()}, p)
    with pytest.raises(BadInputError, match="not a readable checkpoint") as err:
        load_checkpoint(p)
    assert "code ran" not in capsys.readouterr().out
    msg = err.value.message
    assert "(print)" in msg and "weights-only" in msg and "weights_only=False" not in msg, msg
