"""``CalibBEV.per_camera`` (each camera alone from the fused pass's encodings) against the network run on frames
that hold only that camera, and ``optimize_for_inference`` against the network it rewrote."""

from __future__ import annotations

import copy

import pytest
import torch

from calibbev.model.calibbev import CalibBatch, CalibBEV
from calibbev.model.optimize import fold_batchnorm, optimize_for_inference
from tests.calibbev.model.toy import make_batch, tiny_config


def _model(seed: int = 0) -> CalibBEV:
    torch.manual_seed(seed)
    cfg = tiny_config(**{"bev.decoder_norm": "batch"})  # BatchNorm everywhere, so the fold has pairs to fold
    model = CalibBEV(cfg)
    # Untrained heads start at 1/50 scale and predict almost the identity; make them predict real corrections so a
    # wrong camera or a skipped stage shows in the comparison.
    with torch.no_grad():
        for dec in (model.implicit, model.explicit):
            for head in (dec.head.trans, dec.head.rot):
                head[-1].weight.normal_(0, 0.5)
        for m in model.modules():  # non-trivial running statistics for the BatchNorm fold
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    return model.eval()


def _only_camera(batch: CalibBatch, c: int) -> CalibBatch:
    return CalibBatch(images=batch.images[:, c:c + 1], K=batch.K[:, c:c + 1], rig_T_cam=batch.rig_T_cam[:, c:c + 1],
                      cam_mask=batch.cam_mask[:, c:c + 1], points=batch.points, vol_T_rig=batch.vol_T_rig)


@pytest.mark.parametrize("iterations", [0, 1])
def test_per_camera_equals_single_camera_runs(iterations: int) -> None:
    model = _model()
    batch, _ = make_batch(model.cfg, 3, seed=1, n_cams=2)
    with torch.inference_mode():
        out = model(batch, run_explicit=False)
        got = model.per_camera(batch, out, iterations)
        assert got.shape == (3, 2, 4, 4)
        for c in range(2):
            single = _only_camera(batch, c)
            o = model(single, run_explicit=False)
            want = model.refine(single, iterations, out=o)[0] if iterations else o.delta_coarse
            torch.testing.assert_close(got[:, c], want, atol=1e-5, rtol=1e-4)
        # the two cameras see different things, so their estimates differ (the comparison above is not vacuous)
        assert float((got[:, 0] - got[:, 1]).abs().max()) > 1e-3
        # rows: a subset of the batch gives the same rows
        torch.testing.assert_close(model.per_camera(batch, out, iterations, rows=[2, 0]), got[[2, 0]], atol=1e-4,
                                   rtol=1e-4)  # another batch size: other kernels, other round-off


def test_per_camera_in_chunks_equals_one_batch() -> None:
    model = _model()
    batch, _ = make_batch(model.cfg, 2, seed=4, n_cams=2)
    with torch.inference_mode():
        out = model(batch, run_explicit=False)
        whole = model.per_camera(batch, out, 1)
        model.per_camera_chunk_bytes = 1  # one (frame, camera) slot per chunk
        chunked = model.per_camera(batch, out, 1)
    torch.testing.assert_close(chunked, whole, atol=1e-4, rtol=1e-4)  # other batch sizes: other round-off


def test_per_camera_padding_slot_is_identity() -> None:
    model = _model()
    batch, _ = make_batch(model.cfg, 2, seed=2, n_cams=2)
    batch.cam_mask[1, 1] = False  # frame 1 has only its first camera
    with torch.inference_mode():
        out = model(batch, run_explicit=False)
        got = model.per_camera(batch, out, 1)
        one = model.per_camera(CalibBatch(**{**batch.__dict__}), out, 1, rows=[0])
    torch.testing.assert_close(got[1, 1], torch.eye(4))
    assert float((got[1, 0] - torch.eye(4)).abs().max()) > 1e-4
    torch.testing.assert_close(got[0], one[0])


def test_fold_batchnorm_keeps_the_function() -> None:
    model = _model()
    folded = copy.deepcopy(model)
    n = fold_batchnorm(folded)
    resnets = [model.image_encoder.backbone, model.implicit.resnet, model.explicit.resnet]
    assert n == sum(isinstance(m, torch.nn.BatchNorm2d) for r in resnets for m in r.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    batch, _ = make_batch(model.cfg, 2, seed=3)
    with torch.inference_mode():
        a = model(batch, run_explicit=True)
        b = folded(batch, run_explicit=True)
        c = optimize_for_inference(copy.deepcopy(model))(batch, run_explicit=True)
    for x in (b, c):
        torch.testing.assert_close(x.delta, a.delta, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(x.f_rgb, a.f_rgb, atol=1e-4, rtol=1e-3)


def test_fold_batchnorm_refuses_training_mode() -> None:
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(_model().train())
