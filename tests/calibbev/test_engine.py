"""Engine mechanics on simulated frames with a tiny untrained model: result structure and consistency, frame
selection, failure modes, cancellation, CLI. Accuracy targets with the shipped model: test_engine_targets.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from calibbev import geometry as g
from calibbev.cli import main
from calibbev.data.frame import LidarSweep
from calibbev.engine import CalibrationOptions, apply_result, calibrate, load_model, select_frames
from calibbev.errors import BadInputError, CancelledError, ConflictError, InsufficientDataError, NotFoundError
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
        assert c.points_in_view > 1000 and 0 < c.coverage <= 1 and c.status in ("ok", "inconclusive")
        assert c.overlay and (tmp_path / c.overlay).stat().st_size > 1000
        assert c.disagreement is not None and c.estimate_rig_T_lidar is not None
    rot, trans = g.rotation_geodesic_deg(T, rig.base_T("lidar_top")), np.linalg.norm(T[:3, 3] - rig.base_T(
        "lidar_top")[:3, 3])
    assert lr.delta_from_prior.rot_deg == pytest.approx(rot, abs=1e-6)
    assert lr.delta_from_prior.trans_m == pytest.approx(trans, abs=1e-9)
    assert lr.frames_used + lr.frames_rejected == 4
    assert set(res.artifacts) == {c.overlay for c in lr.cameras} | {"overlays_lidar_top.png", "review.mcap"}
    # the frames it used, listed; its review log (tests/calibbev/test_review_log.py) holds those frames
    assert [(r.index, r.stamp_ns) for r in res.frames] == [(f.index, f.timestamp_ns) for f in frames[:4]]
    from calibbev.data.mcap_log import open_log

    topics = {t.name: t.count for t in open_log(tmp_path / "review.mcap").inventory().topics}
    assert topics["/lidar_top/points"] == 4 and topics["/cam_front/projected/lidar_top/estimate"] == 4
    assert "review_log_s" in res.timings_s
    assert stages[-1] == ("done", 1.0) and {"inference", "edge_align"} <= {s for s, _ in stages}
    assert {"read_s", "inference_s", "total_s"} <= set(res.timings_s)
    json.loads(res.model_dump_json())  # serialisable
    # four frames are fewer than the paired test needs, but 24 views of six cameras are enough: the true rig is
    # confirmed over views, and a confirmed rig has nothing to apply
    assert lr.verdict == "confirmed" and lr.evidence.unit == "view", lr.verdict_reason
    with pytest.raises(ConflictError, match="nothing to apply"):
        apply_result(rig, res)


def test_applying_a_calibrated_result_moves_only_that_lidar(rig, from_drift):
    prior, res = from_drift
    new = apply_result(prior, res)
    T = np.array(res.lidars[0].rig_T_lidar)
    np.testing.assert_allclose(new.base_T("lidar_top"), T, atol=1e-9)
    np.testing.assert_allclose(new.base_T("cam_front"), prior.base_T("cam_front"), atol=1e-12)
    assert new.sensor("lidar_top").extrinsic.source == "calibrated"
    other = Rig.parse({**json.loads(rig.to_json()), "sensors": [s for s in json.loads(rig.to_json())["sensors"]
                                                                if s["id"] != "lidar_top"]})
    with pytest.raises(NotFoundError, match="lidar_top"):
        apply_result(other, res)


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
    # the review log from the log again (`calibbev export --format mcap`) is the one the engine wrote
    assert main(["export", "--result", str(out / "result.json"), "--log", str(log), "--format", "mcap", "--rig",
                 str(tiny_rig_path), "--out", str(tmp_path / "review.mcap")]) == 0
    assert "review log:" in capsys.readouterr().out
    from mcap.reader import make_reader

    def messages(path: Path) -> list[tuple[str, int, bytes]]:
        with open(path, "rb") as f:
            return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=False)
                    if not c.topic.endswith("/compressed")]  # JPEGs of the same pixels may differ in bytes

    assert messages(tmp_path / "review.mcap") == messages(out / "overlays" / "review.mcap")
    exported = tmp_path / "rig.json"
    # three frames are decided over the cameras' views: the true rig is confirmed, and there is nothing to export
    assert res["lidars"][0]["verdict"] == "confirmed" and res["lidars"][0]["evidence"]["unit"] == "view"
    assert main(["export", "--result", str(out / "result.json"), "--rig", str(tiny_rig_path), "--format",
                 "calibbev", "--out", str(exported)]) == 2
    assert "nothing to apply" in capsys.readouterr().err and not exported.exists()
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


EIGHT = CalibrationOptions(max_frames=8, per_camera_frames=2, bootstrap=10, overlays=False)


def _err(T: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    return float(g.rotation_geodesic_deg(T, ref)), float(np.linalg.norm(T[:3, 3] - ref[:3, 3]))


def _perturbed(rig: Rig, deg: float, m: float) -> Rig:
    delta = g.make_se3(np.asarray(g.euler_zyx_to_matrix(np.radians([deg, -deg / 2, deg / 3]))), np.array([m, -m, m]))
    return rig.with_sensor_pose("lidar_top", rig.base_T("lidar_top") @ delta, "prior")


@pytest.fixture(scope="module")
def from_truth(rig, frames, model):
    return calibrate(rig, frames, EIGHT, model=model)


@pytest.fixture(scope="module")
def from_drift(rig, frames, model):
    prior = _perturbed(rig, 1.5, 0.06)
    return prior, calibrate(prior, frames, EIGHT, model=model)


def test_the_true_rig_is_never_reported_as_drifted(rig, from_truth):
    (lr,) = from_truth.lidars
    T, truth = np.array(lr.rig_T_lidar), rig.base_T("lidar_top")
    assert not lr.drift
    if lr.verdict == "calibrated":  # allowed only to within what a calibration is good for
        r, t = _err(T, truth)
        assert r <= 0.4 and t <= 0.05, (r, t, lr.verdict_reason)
    else:
        assert lr.verdict in ("confirmed", "inconclusive") and np.array_equal(T, truth), lr.verdict_reason
    assert lr.verdict_reason.startswith(lr.verdict)


def test_a_drifted_prior_is_calibrated_closer_to_the_truth(rig, from_drift):
    prior, res = from_drift
    (lr,) = res.lidars
    assert lr.verdict == "calibrated", lr.verdict_reason
    T, truth = np.array(lr.rig_T_lidar), rig.base_T("lidar_top")
    e, e_prior = _err(T, truth), _err(prior.base_T("lidar_top"), truth)
    assert e[0] < e_prior[0] and e[1] < e_prior[1], (e, e_prior)
    assert lr.drift and lr.delta_from_prior.rot_deg > 0.5
    ev = lr.evidence
    assert ev is not None and ev.p_value is not None and ev.p_value <= ev.alpha
    assert ev.result_cost < ev.prior_cost * (1 - ev.min_gain)
    u = lr.uncertainty
    assert u.method == "evidence" and u.bound_rot_deg >= 2 * u.rot_deg - 1e-12 and u.bound_trans_m > 0
    assert e[0] <= u.bound_rot_deg and e[1] <= u.bound_trans_m  # the stated bound covers the true error here
    # per axis: the bound holds the axes' root sum of squares, and a calibrated six-camera log pins every axis
    assert u.profile_rot_deg is not None and u.profile_trans_m is not None
    assert u.bound_rot_deg >= float(np.sqrt(np.sum(np.square(u.profile_rot_deg)))) - 1e-9
    assert u.bound_trans_m >= float(np.sqrt(np.sum(np.square(u.profile_trans_m)))) - 1e-9
    assert u.weak_directions == [] and max(u.profile_rot_deg) <= 1.0 and max(u.profile_trans_m) <= 0.1
    ea = lr.edge_alignment
    assert ea is not None and ea.applied and res.timings_s["edge_align_s"] > 0
    assert res.timings_s["per_camera_s"] == 0  # each camera's own estimate came from the edges
    for c in lr.cameras:  # each camera's own estimate is a rotation about that camera (rotation-only solve)
        own = np.array(c.estimate_rig_T_lidar)
        cam = rig.base_T(c.camera_id)
        np.testing.assert_allclose((np.linalg.inv(cam) @ own)[:3, 3], (np.linalg.inv(cam) @ T)[:3, 3], atol=1e-9)


def test_the_evidence_is_consistent(rig, from_drift):
    prior, res = from_drift
    (lr,) = res.lidars
    ev = lr.evidence
    names = [c.name for c in ev.candidates]
    assert names[:2] == ["prior", "network"] and any(n.startswith("edges from") for n in names)
    base = ev.candidates[0]
    assert (base.gain, base.p_value, base.from_prior.rot_deg) == (0.0, 1.0, 0.0)
    assert base.held_out_cost == pytest.approx(ev.prior_cost)
    np.testing.assert_allclose(np.array(ev.candidates[1].rig_T_lidar), np.array(lr.network_rig_T_lidar))
    chosen = min(ev.candidates[1:], key=lambda c: c.held_out_cost)
    assert ev.result_cost == pytest.approx(chosen.held_out_cost)
    for c in ev.candidates:  # a candidate's distance from the prior is what its pose says
        assert c.from_prior.rot_deg == pytest.approx(
            g.rotation_geodesic_deg(np.array(c.rig_T_lidar), prior.base_T("lidar_top")), abs=1e-6)
        assert 0 <= c.p_value <= 1 and 0 <= c.held_out_cost <= 1
    assert sum(c.views for c in ev.cameras) == ev.views and sum(c.samples for c in ev.cameras) == ev.samples
    assert ev.frames == 8 and ev.folds == 5 and ev.views <= 8 * len(rig.cameras)


def test_too_few_frames_are_inconclusive_and_keep_the_prior(rig, frames, model):
    """One frame of six cameras is six views, fewer than the paired test needs (seven frames, or as many views)."""
    prior = _perturbed(rig, 1.5, 0.06)
    res = calibrate(prior, frames[:1], FAST, model=model)
    (lr,) = res.lidars
    assert lr.verdict == "inconclusive" and "1 frame (6 views)" in lr.verdict_reason and lr.evidence is None, \
        lr.verdict_reason
    np.testing.assert_array_equal(np.array(lr.rig_T_lidar), prior.base_T("lidar_top"))
    assert not lr.drift and lr.delta_from_prior.rot_deg == 0.0
    assert lr.network_rig_T_lidar is not None and any(w.startswith("inconclusive") for w in lr.warnings)
    assert all(c.status != "suspect" for c in lr.cameras)  # no held-out evidence, no suspect


def test_solutions_that_cannot_be_told_apart_are_inconclusive(rig, frames, model, monkeypatch):
    """With no tolerance for agreement and the data taken to pin each solution down exactly (a zero profile bound),
    the solutions from different starts are distinct optima that beat the prior equally: the objective looks
    multi-modal, so the prior is kept. Solutions within the best one's profile bound are one optimum: with the real
    bound such a run is calibrated (test_a_drifted_prior_is_calibrated_closer_to_the_truth)."""
    from calibbev.engine import edges as engine_edges

    prior = _perturbed(rig, 1.5, 0.06)
    opts = EIGHT.replace(edge_agree_deg=0.0, edge_agree_m=0.0)
    monkeypatch.setattr(engine_edges, "profile_bound", lambda *a, **k: engine_edges.ProfileBound(0.0, 0.0))
    (lr,) = calibrate(prior, frames, opts, model=model).lidars
    assert lr.verdict == "inconclusive" and "cannot tell them apart" in lr.verdict_reason, lr.verdict_reason
    np.testing.assert_array_equal(np.array(lr.rig_T_lidar), prior.base_T("lidar_top"))
    assert not lr.drift


def test_without_edge_alignment_the_prior_stands_and_the_network_estimates_each_camera(rig, frames, model):
    prior = _perturbed(rig, 1.5, 0.06)
    opts = CalibrationOptions(max_frames=4, per_camera_frames=2, bootstrap=10, edge_align=False)
    res = calibrate(prior, frames[:4], options=opts, model=model)
    (lr,) = res.lidars
    assert lr.verdict == "inconclusive" and "edge alignment is off" in lr.verdict_reason
    np.testing.assert_array_equal(np.array(lr.rig_T_lidar), prior.base_T("lidar_top"))
    assert lr.edge_alignment is None and lr.uncertainty.method == "frame_spread"
    assert lr.uncertainty.bootstrap is not None
    assert res.timings_s["per_camera_s"] > 0 and "edge_align_s" not in res.timings_s
    assert all(c.estimate_rig_T_lidar is not None and c.status != "suspect" for c in lr.cameras)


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
    assert lr.edge_alignment is None and lr.verdict == "inconclusive"
    assert any("edge alignment skipped" in w and "depth contours" in w for w in lr.warnings)
    assert lr.uncertainty.method == "frame_spread"


def test_results_validate_against_the_committed_json_schema(from_drift, from_truth):
    import jsonschema

    from calibbev.results import result_json_schema

    path = Path(__file__).resolve().parents[2] / "docs" / "schemas" / "calibration-result.schema.json"
    committed = json.loads(path.read_text())
    assert committed == result_json_schema(), "stale: run `python -m calibbev.results`"
    for res in (from_drift[1], from_truth):
        jsonschema.validate(json.loads(res.model_dump_json()), committed)
    bad = json.loads(from_truth.model_dump_json())
    bad["lidars"][0]["verdict"] = "probably"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, committed)


def test_exporting_a_calibrated_result(tmp_path, from_drift, capsys):
    prior, res = from_drift
    (tmp_path / "result.json").write_text(res.model_dump_json())
    prior.save(tmp_path / "prior.json")
    exported = tmp_path / "rig.json"
    assert main(["export", "--result", str(tmp_path / "result.json"), "--rig", str(tmp_path / "prior.json"),
                 "--format", "calibbev", "--out", str(exported)]) == 0
    np.testing.assert_allclose(Rig.load(exported).base_T("lidar_top"), np.array(res.lidars[0].rig_T_lidar),
                               atol=1e-9)


def test_stages_work_on_a_spread_subset_of_the_selected_frames(rig, frames, model):
    """work_frames: the network runs on a spread subset (at least the edge and per-camera frames), the selection
    still reads every frame; None runs it on all of them."""
    opts = CalibrationOptions(max_frames=8, per_camera_frames=2, edge_frames=3, bootstrap=10, work_frames=4,
                              edge_align=False)
    res = calibrate(rig, frames, opts, model=model)
    (lr,) = res.lidars
    assert res.frames_total == 8 and lr.frames_used + lr.frames_rejected == 4
    res = calibrate(rig, frames, opts.replace(work_frames=None), model=model)
    assert res.lidars[0].frames_used + res.lidars[0].frames_rejected == 8
    res = calibrate(rig, frames, opts.replace(work_frames=1, edge_frames=5), model=model)  # never below edge_frames
    assert res.lidars[0].frames_used + res.lidars[0].frames_rejected == 5


def test_edge_frames_grow_until_enough_samples_are_in_view(rig, frames, model):
    """edge_frames is the floor; more frames (up to edge_frames_max) are added while the ones taken hold fewer than
    edge_samples depth-edge samples in view at the prior."""
    few = EIGHT.replace(edge_frames=4, edge_samples=0, per_camera=False, evidence_min_frames=2)
    (lr,) = calibrate(rig, frames, few, model=model).lidars
    assert lr.edge_alignment is not None and lr.edge_alignment.frames == 4
    many = few.replace(edge_samples=10**9, edge_frames_max=6)
    (lr,) = calibrate(rig, frames, many, model=model).lidars
    assert lr.edge_alignment is not None and lr.edge_alignment.frames == 6


def test_a_short_log_of_several_cameras_is_decided_over_views(rig, frames, model):
    """Three frames cannot reach alpha = 0.01 as units of the paired test (2^-3 = 0.125 at best); the views of six
    cameras can (18 units): a drifted prior is calibrated to the truth, and the evidence says its unit is the view.
    One camera over the same three frames has three views: inconclusive by their count, the prior kept."""
    prior = _perturbed(rig, 1.5, 0.06)
    short = EIGHT.replace(max_frames=3, edge_frames=3, edge_frames_max=3)
    (lr,) = calibrate(prior, frames[:3], short, model=model).lidars
    assert lr.evidence is not None and lr.evidence.unit == "view" and lr.evidence.frames == 3
    assert lr.verdict == "calibrated", lr.verdict_reason
    r, t = _err(np.array(lr.rig_T_lidar), rig.base_T("lidar_top"))
    assert r < 0.2 and t < 0.02, (r, t)

    d = rig.to_dict()
    d["sensors"] = [s for s in d["sensors"] if s["type"] != "camera" or s["id"] == "cam_front"]
    one = Rig.parse(d)
    one_prior = one.with_sensor_pose("lidar_top", prior.base_T("lidar_top"), "prior")
    from dataclasses import replace

    front = [replace(f, images={"cam_front": f.images["cam_front"]}) for f in frames[:3]]
    (lr,) = calibrate(one_prior, front, short.replace(per_camera=False), model=model).lidars
    assert lr.verdict == "inconclusive" and "need 7 frames" in lr.verdict_reason, lr.verdict_reason
    np.testing.assert_allclose(np.array(lr.rig_T_lidar), prior.base_T("lidar_top"), atol=1e-12)  # the rig's JSON


def test_network_estimates_outside_the_trained_range_are_not_used(rig, frames, model, monkeypatch):
    """Every frame's estimate out of the checkpoint's range: none is aggregated, the prior stands in as the
    network's candidate, the result counts them and warns; the shipped checkpoint knows its range (mix)."""
    import sys

    from calibbev.data.perturb import trained_range

    C = sys.modules["calibbev.engine.calibrate"]  # the module (the package's name `calibrate` is the function)

    prior = _perturbed(rig, 1.5, 0.06)
    monkeypatch.setattr(C, "in_trained_range", lambda lm, inputs, est, opts: np.zeros(len(est), bool))
    monkeypatch.setattr(model, "trained", trained_range("drift"))
    (lr,) = calibrate(prior, frames[:4], EIGHT.replace(max_frames=4, per_camera=False), model=model).lidars
    assert lr.frames_out_of_range == 4 and lr.frames_used == 0
    np.testing.assert_allclose(np.array(lr.network_rig_T_lidar), prior.base_T("lidar_top"), atol=1e-12)
    assert any("4 of 4 frames" in w and "±3°" in w and "prior stands in" in w for w in lr.warnings), lr.warnings
    assert load_model().trained == trained_range("mix")


def test_directions_the_data_do_not_pin_down_keep_the_priors_values(rig, frames, model, monkeypatch):
    """The degeneracy-aware update: when the best candidate's profile leaves the translation along the LiDAR's x
    unpinned (forced here: the real profile is taken, and that axis's reach is set past the limit unless the
    candidate keeps it), the engine solves again from the prior with that axis held, and that candidate, if the
    held-out test and its own profile accept it, is the result: calibrated, with the axis at the prior's value
    and named in the reason and in ``kept_from_prior``."""
    from calibbev.engine import edges as engine_edges

    real = engine_edges.profile_bound

    def weak_x(*a, **k):
        pb = real(*a, **k)
        if 3 in k.get("fixed", ()):
            return pb
        trans = list(pb.trans_axes_m or (0.0, 0.0, 0.0))
        trans[0] = 1.0
        return engine_edges.ProfileBound(pb.rot_deg, float(np.linalg.norm(trans)), pb.rot_axes_deg, tuple(trans))

    monkeypatch.setattr(engine_edges, "profile_bound", weak_x)
    prior = _perturbed(rig, 1.5, 0.06)
    (lr,) = calibrate(prior, frames, EIGHT, model=model).lidars
    assert lr.verdict == "calibrated", lr.verdict_reason
    assert "translation along x kept" in lr.verdict_reason and "keep the prior's values" in lr.verdict_reason
    u = lr.uncertainty
    assert u.kept_from_prior == ["translation along x"] and u.profile_trans_m[0] is None
    P, T = prior.base_T("lidar_top"), np.array(lr.rig_T_lidar)
    rel = np.linalg.inv(P) @ T
    # held along the prior's own x (each LM step moves in the current frame, so a rotation of ~1.5° lets a trace
    # of the other axes' motion into it: well under a millimetre here)
    assert abs(rel[0, 3]) < 2e-3, rel[:3, 3]
    truth = rig.base_T("lidar_top")
    e, e_prior = _err(T, truth), _err(P, truth)
    assert e[0] < e_prior[0] / 3, (e, e_prior)  # the rotation is corrected
    # with the option off the same log stays inconclusive: the full candidate is not pinned down
    (off,) = calibrate(prior, frames, EIGHT.replace(partial_update=False), model=model).lidars
    assert off.verdict == "inconclusive" and "translation along x" in off.verdict_reason, off.verdict_reason


def test_fixed_axes_keep_their_start_and_the_translation_fixed_is_the_rotation_only_solve(rig, frames):
    from calibbev.edge_align import AlignConfig
    from calibbev.engine.edges import _FUSED, _axis_words, _views, edge_frames

    efs = edge_frames(rig, frames[:3], "lidar_top", use_motion=False)
    views, _ = _views(rig, efs, [c.id for c in rig.cameras], rig.base_T("lidar_top"))
    from calibbev.edge_align import EdgeProblem

    start = _perturbed(rig, 1.0, 0.04).base_T("lidar_top")
    prob = EdgeProblem(views)
    a = prob.solve(start, _FUSED.replace(fixed=(3, 4, 5))).a_T_lidar
    b = prob.solve(start, _FUSED.replace(rotation_only=True)).a_T_lidar
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(prob.solve(start, _FUSED.replace(fixed=(0, 1, 2, 3, 4, 5))).a_T_lidar, start)
    with pytest.raises(ValueError, match="fixed axes"):
        AlignConfig(fixed=(6,))
    assert _axis_words((0, 3, 5)) == "rotation about x, translation along x and z"
    assert _axis_words((3, 4, 5)) == "translation along x, y and z"


def test_the_held_axes_coupling_bounds_how_far_the_moved_axes_follow_a_held_one(rig, frames):
    """held_axes_coupling: with the translation along the LiDAR's x held, a solve whose held value is off by up to
    the reach given moves the free components by no more than the coupling reported for that reach; a reach of zero
    (or of a free axis) couples nothing."""
    from calibbev.edge_align import EdgeProblem
    from calibbev.edge_align import _exp as exp_se3
    from calibbev.engine.edges import _FUSED, _views, edge_frames, held_axes_coupling
    from calibbev.engine.evidence import ProfileBound

    truth = rig.base_T("lidar_top")
    efs = edge_frames(rig, frames, "lidar_top")
    views, _ = _views(rig, efs, [c.id for c in rig.cameras], truth)
    problem = EdgeProblem(views)
    held = (3,)
    base = problem.solve(truth, _FUSED.replace(fixed=held)).a_T_lidar
    reach = ProfileBound(0.0, 0.2, (0.0, 0.0, 0.0), (0.2, 0.0, 0.0))
    c_r, c_t = held_axes_coupling(problem, base, held, reach)
    assert c_r > 0 or c_t > 0
    assert held_axes_coupling(problem, base, held, ProfileBound(0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.3, 0.3))) == \
        (0.0, 0.0)  # no reach along the held axis; the free axes' reach does not count
    for delta in (0.1, -0.15):
        xi = np.zeros(6)
        xi[3] = delta
        sol = problem.solve(base @ exp_se3(xi), _FUSED.replace(fixed=held)).a_T_lidar
        rel = np.linalg.inv(base) @ sol
        assert abs(rel[0, 3] - delta) < 2e-3  # held
        moved_r = g.rotation_geodesic_deg(sol, base)
        moved_t = float(np.linalg.norm(rel[1:3, 3]))
        assert moved_r <= c_r + 0.02 and moved_t <= c_t + 0.002, (delta, moved_r, moved_t, c_r, c_t)
