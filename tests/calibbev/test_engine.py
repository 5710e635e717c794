"""Engine mechanics on simulated frames with a tiny untrained model: result structure and consistency, frame
selection, failure modes, cancellation, CLI. Accuracy targets with the shipped model: test_engine_targets.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.cli import main
from calibbev.data.frame import LidarSweep
from calibbev.engine import CalibrationOptions, apply_result, calibrate, load_model, select_frames
from calibbev.errors import BadInputError, CancelledError, InsufficientDataError, NotFoundError
from calibbev.rig import Rig
from calibbev.sim.simulate import simulate

FAST = CalibrationOptions(max_frames=4, per_camera_frames=2, bootstrap=10)


@pytest.fixture(scope="module")
def rig(tiny_rig_path):
    return Rig.load(tiny_rig_path)


@pytest.fixture(scope="module")
def frames(rig):
    return list(simulate(rig, 8, seed=21))


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


@pytest.mark.slow
def test_result_is_consistent_and_complete(rig, frames, model, tmp_path):
    stages = []
    res = calibrate(rig, frames[:4], options=FAST, model=model, artifacts_dir=tmp_path,
                    progress=lambda s, f: stages.append((s, f)))
    (lr,) = res.lidars
    T = np.array(lr.rig_T_lidar)
    np.testing.assert_allclose(T[:3, 3], [lr.translation.x, lr.translation.y, lr.translation.z])
    q = [lr.rotation.qw, lr.rotation.qx, lr.rotation.qy, lr.rotation.qz]
    np.testing.assert_allclose(g.quat_to_matrix(np.array(q)), T[:3, :3], atol=1e-9)
    assert [c.camera_id for c in lr.cameras] == [c.id for c in rig.cameras]
    for c in lr.cameras:
        np.testing.assert_allclose(np.array(c.cam_T_lidar), np.linalg.inv(rig.base_T(c.camera_id)) @ T, atol=1e-9)
        assert c.points_in_view > 1000 and 0 < c.coverage <= 1 and c.status in ("ok", "suspect")
        assert c.overlay and (tmp_path / c.overlay).stat().st_size > 1000
        assert c.disagreement is not None and c.estimate_rig_T_lidar is not None
    rot, trans = g.rotation_geodesic_deg(T, rig.base_T("lidar_top")), np.linalg.norm(T[:3, 3] - rig.base_T(
        "lidar_top")[:3, 3])
    assert lr.delta_from_prior.rot_deg == pytest.approx(rot, abs=1e-6)
    assert lr.delta_from_prior.trans_m == pytest.approx(trans, abs=1e-9)
    assert lr.frames_used + lr.frames_rejected == 4
    assert set(res.artifacts) == {c.overlay for c in lr.cameras} | {"overlays_lidar_top.png"}
    assert stages[-1] == ("done", 1.0) and {"inference", "edge_align"} <= {s for s, _ in stages}
    assert {"read_s", "inference_s", "total_s"} <= set(res.timings_s)
    json.loads(res.model_dump_json())  # serialisable
    # applying the result moves only the LiDAR
    new = apply_result(rig, res)
    np.testing.assert_allclose(new.base_T("lidar_top"), T, atol=1e-9)
    np.testing.assert_allclose(new.base_T("cam_front"), rig.base_T("cam_front"), atol=1e-12)
    assert new.sensor("lidar_top").extrinsic.source == "calibrated"


def test_selection_spreads_frames(rig, frames):
    sel = select_frames(frames, rig, ["lidar_top"], CalibrationOptions(max_frames=3))
    idx = [f.index for f in sel.frames]
    assert len(idx) <= 3 and idx[0] == 0 and idx[-1] >= 4  # spread over the stream, not the first three
    assert sel.skipped["decimated"] == 8 - len(idx)
    # the time window is not the selection's business (the source applies it): it has no such option
    with pytest.raises(BadInputError, match="start_ns"):
        CalibrationOptions(max_frames=50, start_ns=frames[2].timestamp_ns)


def test_failure_modes(rig, frames, model):
    with pytest.raises(InsufficientDataError, match="no usable frames"):
        calibrate(rig, [], options=FAST, model=model)
    with pytest.raises(NotFoundError, match="'lidar_nope' is not a LiDAR"):
        calibrate(rig, frames[:2], FAST.replace(lidar_ids=["lidar_nope"]), model=model)
    with pytest.raises(NotFoundError, match="not a LiDAR"):
        calibrate(rig, frames[:2], FAST.replace(lidar_ids=["cam_front"]), model=model)
    with pytest.raises(BadInputError, match="needs a rig"):
        calibrate(None, frames[:2], FAST, model=model)
    big = json.loads(rig.to_json())
    for s in big["sensors"]:
        if s["type"] == "camera":
            s["intrinsics"]["width"] = 512
    with pytest.raises(InsufficientDataError, match="does_not_match_rig"):
        calibrate(Rig.parse(big), frames[:2], options=FAST, model=model)


def test_camera_without_points_is_insufficient_data(rig, frames, model):
    # remove every point that cam_back sees
    K = rig.sensor("cam_back").intrinsics.K
    cut = []
    for f in frames[:3]:
        xyz = f.clouds["lidar_top"].xyz
        uv, _, front = g.project_points(K, rig.T("cam_back", "lidar_top"), xyz.astype(np.float64))
        seen = front & (uv[:, 0] > -20) & (uv[:, 0] < 276) & (uv[:, 1] > -20) & (uv[:, 1] < 148)
        f2 = type(f)(timestamp_ns=f.timestamp_ns, images=f.images, index=f.index,
                     clouds={"lidar_top": LidarSweep(f.clouds["lidar_top"].points[~seen], f.timestamp_ns)})
        cut.append(f2)
    res = calibrate(rig, cut, options=FAST, model=model)
    back = next(c for c in res.lidars[0].cameras if c.camera_id == "cam_back")
    assert back.status == "insufficient_data" and back.points_in_view < 50
    assert "cannot be checked" in back.message


def test_cancellation_between_batches(rig, frames, model):
    calls = []

    def cancel() -> bool:
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(CancelledError):
        calibrate(rig, frames[:4], options=CalibrationOptions(max_frames=4, bootstrap=0),
                  model=model.with_runtime(batch_size=1), should_cancel=cancel)


@pytest.mark.slow
def test_calibrate_and_export_cli(rig, frames, tiny_rig_path, tiny_checkpoint, tmp_path, capsys):
    from calibbev.data.mcap_write import write_log

    log = tmp_path / "drive.mcap"
    write_log(log, rig, frames[:4])
    out = tmp_path / "cal"
    args = ["calibrate", "--rig", str(tiny_rig_path), "--log", str(log), "--out", str(out), "--checkpoint",
            str(tiny_checkpoint), "--max-frames", "3", "--no-progress"]
    assert main(args) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["lidars"][0]["lidar_id"] == "lidar_top" and len(res["lidars"][0]["cameras"]) == 6
    assert (out / "overlays" / "overlays_lidar_top.png").is_file()
    assert "cam_back_left" in capsys.readouterr().out
    exported = tmp_path / "rig.json"
    assert main(["export", "--result", str(out / "result.json"), "--rig", str(tiny_rig_path), "--format",
                 "calibbev", "--out", str(exported)]) == 0
    np.testing.assert_allclose(Rig.load(exported).base_T("lidar_top"), np.array(res["lidars"][0]["rig_T_lidar"]),
                               atol=1e-9)
    assert main([*args[:-1], "--lidar", "nope", "--no-progress"]) == 2
    assert "not a LiDAR" in capsys.readouterr().err


def test_precision_bf16_stays_close_to_fp32_and_is_reported(rig, frames, model):
    opts = CalibrationOptions(max_frames=3, per_camera_frames=2, bootstrap=0, overlays=False)
    a = calibrate(rig, frames[:3], opts, model=model.with_runtime(precision="fp32"))
    b = calibrate(rig, frames[:3], opts, model=model.with_runtime(precision="bf16"))
    assert (a.model.precision, b.model.precision) == ("fp32", "bf16")
    Ta, Tb = np.array(a.lidars[0].rig_T_lidar), np.array(b.lidars[0].rig_T_lidar)
    # bf16 layers move the estimate a little (measured on the shipped model: 0.02° / 2 mm per frame on drift), not
    # a lot: geometry and the neighbour search stay float32
    assert g.rotation_geodesic_deg(Ta, Tb) < 0.5 and np.linalg.norm(Ta[:3, 3] - Tb[:3, 3]) < 0.05
    for ca, cb in zip(a.lidars[0].cameras, b.lidars[0].cameras, strict=True):
        assert ca.disagreement is not None and cb.disagreement is not None
        assert abs(ca.disagreement.rot_deg - cb.disagreement.rot_deg) < 0.5


def test_unknown_precision_is_refused(model):
    from calibbev.engine import InferenceSettings

    with pytest.raises(BadInputError, match="precision"):
        InferenceSettings(precision="fp16")  # type: ignore[arg-type]
    with pytest.raises(BadInputError, match="precision must be auto, fp32 or bf16"):
        model.with_runtime(precision="fp16")


def test_edge_alignment_is_reported_and_consistent(rig, frames, model):
    res = calibrate(rig, frames[:4], options=FAST, model=model)
    (lr,) = res.lidars
    ea = lr.edge_alignment
    assert ea is not None and ea.frames == 4 and ea.samples > 0 and 0 <= ea.inliers <= ea.samples
    # simulated frames: both starts land on one solution, so the stage is applied and replaces the network's
    # per-camera passes
    assert ea.applied, ea.reason
    assert res.timings_s["edge_align_s"] > 0 and res.timings_s["per_camera_s"] == 0
    T, net = np.array(lr.rig_T_lidar), np.array(ea.network_rig_T_lidar)
    assert ea.cost <= ea.cost_start
    assert lr.uncertainty.method == "jackknife" and lr.uncertainty.bootstrap is None
    rot = g.rotation_geodesic_deg(T, net)
    assert ea.change_from_network.rot_deg == pytest.approx(rot, abs=1e-6)
    assert ea.change_from_network.trans_m == pytest.approx(np.linalg.norm(T[:3, 3] - net[:3, 3]), abs=1e-9)
    for c in lr.cameras:  # each camera's own estimate is a rotation about that camera (rotation-only solve)
        own = np.array(c.estimate_rig_T_lidar)
        cam = rig.base_T(c.camera_id)
        assert np.allclose(np.linalg.inv(cam) @ own, np.linalg.inv(cam) @ T, atol=0.2) or c.status == "suspect"
        np.testing.assert_allclose((np.linalg.inv(cam) @ own)[:3, 3], (np.linalg.inv(cam) @ T)[:3, 3],
                                   atol=1e-9)


def test_edge_alignment_declines_when_its_starts_disagree(rig, frames, model):
    """No two solves agree to 0: the stage must decline, keep the network's pose and estimate each camera with the
    network instead."""
    opts = CalibrationOptions(max_frames=4, per_camera_frames=2, bootstrap=10, edge_agree_deg=0.0, edge_agree_m=0.0)
    res = calibrate(rig, frames[:4], options=opts, model=model)
    (lr,) = res.lidars
    ea = lr.edge_alignment
    assert ea is not None and not ea.applied and "two starts" in ea.reason
    np.testing.assert_allclose(np.array(lr.rig_T_lidar), np.array(ea.network_rig_T_lidar), atol=1e-12)
    assert lr.uncertainty.method == "frame_spread" and any("not applied" in w for w in lr.warnings)
    assert res.timings_s["per_camera_s"] > 0
    assert all(c.estimate_rig_T_lidar is not None for c in lr.cameras)


def test_without_edge_alignment_the_network_estimates_each_camera(rig, frames, model):
    opts = CalibrationOptions(max_frames=4, per_camera_frames=2, bootstrap=10, edge_align=False)
    res = calibrate(rig, frames[:4], options=opts, model=model)
    (lr,) = res.lidars
    assert lr.edge_alignment is None and lr.uncertainty.method == "frame_spread"
    assert lr.uncertainty.bootstrap is not None
    assert res.timings_s["per_camera_s"] > 0 and "edge_align_s" not in res.timings_s
    assert all(c.estimate_rig_T_lidar is not None for c in lr.cameras)


def test_a_sweep_without_rings_skips_edge_alignment_with_a_warning(rig, frames, model):
    rng = np.random.default_rng(3)
    odd = []
    for f in frames[:3]:
        d = rng.normal(size=(30000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = np.c_[d * rng.uniform(4, 30, (len(d), 1)), np.full(len(d), 0.3)].astype(np.float32)
        odd.append(type(f)(timestamp_ns=f.timestamp_ns, images=f.images, gt_rig=f.gt_rig, index=f.index,
                           clouds={"lidar_top": LidarSweep(pts, f.timestamp_ns)}))
    res = calibrate(rig, odd, options=FAST, model=model)
    (lr,) = res.lidars
    assert lr.edge_alignment is None
    assert any("edge alignment skipped" in w and "ring-scanning" in w for w in lr.warnings)
    assert lr.uncertainty.method == "frame_spread"
