"""Shared fixtures. Real-data tests read ../shared/data/real (or $CALIBBEV_REAL_DATA) and skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from calibbev.train_config import TINY_MODEL_OVERRIDES

REPO = Path(__file__).resolve().parent.parent
RIGS = REPO / "rigs"
REAL_DATA = Path(os.environ.get("CALIBBEV_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real data not found at {REAL_DATA} (set CALIBBEV_REAL_DATA to its folder)")
    return REAL_DATA


@pytest.fixture(scope="session")
def rigs_dir() -> Path:
    return RIGS


def small_rig_dict(width: int = 256, height: int = 128) -> dict:
    """rigs/synthetic_surround6.json with its images shrunk to ``width x height`` (fast simulation in tests)."""
    import json

    d = json.loads((RIGS / "synthetic_surround6.json").read_text())
    for s in d["sensors"]:
        if s["type"] == "camera":
            i = s["intrinsics"]
            f = width / i["width"]
            i.update(width=width, height=height, fx=i["fx"] * f, fy=i["fy"] * f, cx=width / 2, cy=height / 2)
    return d


@pytest.fixture(scope="session")
def tiny_rig_path(tmp_path_factory) -> Path:
    from calibbev.rig import Rig

    p = tmp_path_factory.mktemp("rigs") / "tiny_rig.json"
    Rig.parse(small_rig_dict()).save(p)
    return p


TINY_MODEL = TINY_MODEL_OVERRIDES  # calibbev/train_config.py


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory, tiny_rig_path) -> Path:
    """An untrained tiny model saved as a checkpoint (exercises code paths, not accuracy)."""
    import torch

    from calibbev.model.calibbev import CalibBEV
    from calibbev.model.checkpoint import save_checkpoint
    from calibbev.train_config import get_train_config

    cfg = get_train_config("lite", {**TINY_MODEL, "data": f"synthetic:{tiny_rig_path}"})
    torch.manual_seed(0)
    model = CalibBEV(cfg.model)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, cfg=cfg, model=model, stage="explicit", step=0, done=True, optimizer=None,
                    scheduler=None, position=0)
    return path
