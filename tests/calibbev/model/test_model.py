from __future__ import annotations

import numpy as np
import pytest
import torch

from calibbev import geometry as g
from calibbev.errors import BadInputError, ShapeError
from calibbev.model.calibbev import CalibBEV
from calibbev.model.losses import calibbev_losses
from tests.calibbev.model.toy import make_batch, tiny_config


def _loss(model, batch, delta_gt, stage):
    out = model(batch)
    return calibbev_losses(out, batch, delta_gt, stage, model.clip_logit_scale, model.cfg.image_size,
                           max_pairs=64)["total"]


def test_forward_shapes_and_composition():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = CalibBEV(cfg).eval()
    batch, _ = make_batch(cfg, 2, seed=0)
    with torch.no_grad():
        out = model(batch, run_explicit=True)
    assert out.delta.shape == (2, 4, 4) and out.coverage.shape == (2, 2)
    torch.testing.assert_close(out.delta, out.delta_fine @ out.delta_coarse)
    torch.testing.assert_close(out.delta_rig, g.se3_inverse(batch.vol_T_rig) @ out.delta @ batch.vol_T_rig)
    assert out.f_rgb.shape == (2, 2, 16, 8, 16) and out.f_pts.shape == (2, 512, 16)
    assert torch.all(out.coverage > 0.05)


def test_bad_batches_are_refused():
    cfg = tiny_config()
    model = CalibBEV(cfg)
    batch, _ = make_batch(cfg, 1, seed=0)
    batch.K = batch.K[:, :1]
    with pytest.raises(ShapeError, match="K must be"):
        model(batch)
    batch, _ = make_batch(cfg, 1, seed=0)
    batch.cam_mask[:] = False
    with pytest.raises(BadInputError, match="at least one camera"):
        model(batch)


@pytest.mark.slow
def test_stage_gradients():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = CalibBEV(cfg)
    batch, delta_gt = make_batch(cfg, 2, seed=1)
    model.set_stage("implicit").train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    # one step first: zero-initialised residual BNs block the gradient of their branch until they move
    _loss(model, batch, delta_gt, "implicit").backward()
    opt.step()
    opt.zero_grad()
    _loss(model, batch, delta_gt, "implicit").backward()
    groups = model.param_groups()
    for name in model.trainable_groups("implicit"):
        for p in groups[name]:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in groups["explicit"])

    model.zero_grad(set_to_none=True)
    model.init_explicit_from_implicit()
    model.set_stage("explicit").train()
    assert not model.image_encoder.training and model.explicit.training
    _loss(model, batch, delta_gt, "explicit").backward()
    for name, params in groups.items():
        for p in params:
            if name == "explicit":
                assert p.grad is not None
            else:
                assert p.grad is None, name
    assert sum(float(p.grad.abs().sum()) for p in groups["explicit"]) > 0


@pytest.mark.slow
def test_tiny_model_overfits_a_handful_of_frames():
    torch.manual_seed(0)
    cfg = tiny_config()
    model = CalibBEV(cfg).set_stage("implicit")
    batch, delta_gt = make_batch(cfg, 4, seed=2)
    rot0 = g.rotation_geodesic_deg(torch.eye(4).expand(4, 4, 4), delta_gt).mean()
    trans0 = delta_gt[:, :3, 3].norm(dim=-1).mean()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    model.train()
    for _ in range(350):
        opt.zero_grad()
        _loss(model, batch, delta_gt, "implicit").backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(batch)
    rot = g.rotation_geodesic_deg(out.delta_coarse, delta_gt).mean()
    trans = (out.delta_coarse[:, :3, 3] - delta_gt[:, :3, 3]).norm(dim=-1).mean()
    assert rot < rot0 / 10, (float(rot0), float(rot))
    assert trans < trans0 / 10, (float(trans0), float(trans))
    assert np.isfinite(float(rot))
