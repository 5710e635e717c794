"""Issue 14's properties on real logs (skipped without ../shared/data/real): from the dataset's own calibration the
engine never reports drift and never moves farther than 0.4° / 0.05 m (the dataset's calibration has errors of its
own: a calibrated move within that is allowed); from a perturbed prior, a ``calibrated`` result is always closer to
the dataset's calibration than the prior was (no confidently wrong result). Measured
values are printed with -s; bench/real.py runs the whole table (docs/RESULTS.md, "Real data")."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.aggregate import residuals
from calibbev.data.perturb import offset_pose
from calibbev.weights import DEFAULT_CHECKPOINT

pytestmark = [pytest.mark.slow, pytest.mark.realdata,
              pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="the shipped checkpoint is absent")]


@pytest.fixture(scope="module")
def model():
    from calibbev.engine import load_model

    return load_model()


@pytest.fixture(scope="module")
def kitti_raw(real_data, tmp_path_factory):
    from calibbev.data.kitti_raw import KittiRawSource
    from calibbev.data.mcap_write import write_log
    from calibbev.engine import McapSource

    src = KittiRawSource(real_data / "kitti_raw_2011_09_26_seq")
    log = write_log(tmp_path_factory.mktemp("kraw") / "kitti_raw.mcap", src.rig, list(src), image_format="jpeg")
    return src.rig, McapSource(path=log)


@pytest.fixture(scope="module")
def dgp(real_data, tmp_path_factory):
    from calibbev.data.dgp import DgpSceneSource
    from calibbev.data.mcap_write import write_log
    from calibbev.engine import McapSource

    src = DgpSceneSource(real_data / "dgp_ddad_test_scene" / "scene_02")
    log = write_log(tmp_path_factory.mktemp("dgp") / "dgp.mcap", src.rig, list(src), image_format="jpeg")
    return src.rig, McapSource(path=log)


def _check(model, truth, source, deg: float, draw: int):
    from calibbev.engine import CalibrationOptions, calibrate

    lid = truth.lidars[0].id
    prior = truth.with_sensor_pose(lid, truth.base_T(lid) @ offset_pose(deg, deg * 0.05, np.random.default_rng(
        [draw, int(deg * 10)])), "prior")
    lr = calibrate(prior, source, CalibrationOptions(overlays=False), model=model).lidars[0]
    gt = truth.base_T(lid)
    e, e_prior = (tuple(float(x[0]) for x in residuals(T[None], gt)) for T in (np.array(lr.rig_T_lidar),
                                                                               prior.base_T(lid)))
    print(f"{deg}° draw {draw}: {lr.verdict}: result {e[0]:.2f}° / {e[1]:.3f} m, prior {e_prior[0]:.2f}° / "
          f"{e_prior[1]:.3f} m; {lr.verdict_reason}")
    assert lr.verdict is not None and lr.verdict_reason.startswith(lr.verdict)
    u = lr.uncertainty  # the directions named as not pinned down are the axes whose own reach passes the limits
    if u.profile_rot_deg is not None:
        opts = CalibrationOptions()
        weak = {f"rotation about {a}" for a, r in zip("xyz", u.profile_rot_deg, strict=True) if r > opts.max_bound_deg}
        weak |= {f"translation along {a}" for a, t in zip("xyz", u.profile_trans_m or (), strict=False)
                 if t > opts.max_bound_m}
        assert set(u.weak_directions) == weak, (u.weak_directions, u.profile_rot_deg, u.profile_trans_m)
        assert u.bound_rot_deg >= float(np.sqrt(np.sum(np.square(u.profile_rot_deg)))) - 1e-9
    if deg == 0:
        assert not lr.drift
        assert lr.verdict != "calibrated" or (e[0] <= 0.4 and e[1] <= 0.05), (e, lr.verdict_reason)
    if deg >= 1:  # a prior this far off must not be confirmed
        assert lr.verdict != "confirmed", lr.verdict_reason
    if lr.verdict == "calibrated" and deg > 0:  # closer than the prior (from the dataset's calibration: the bound
        assert e[0] <= e_prior[0] and e[1] <= e_prior[1], (e, e_prior, lr.verdict_reason)  # above, its own error)
    elif lr.verdict != "calibrated":  # the prior is returned unchanged
        np.testing.assert_array_equal(np.array(lr.rig_T_lidar), prior.base_T(lid))
        assert not lr.drift
    return lr, e


@pytest.mark.parametrize(("deg", "draw"), [(0.0, 0), (2.0, 0), (2.0, 1)])
def test_kitti_raw_sequence(model, kitti_raw, deg, draw):
    _check(model, *kitti_raw, deg, draw)


def test_kitti_raw_from_ten_degrees_is_brought_into_the_basin(model, kitti_raw):
    """A 10° / 0.5 m prior that the pyramid and the rotation search around the prior cannot bring in (before the
    wider starts, this draw was inconclusive): the network's rotation with the prior's translation, searched, and
    a translation search from the lowest solution reach the optimum the dataset's calibration sits at."""
    lr, e = _check(model, *kitti_raw, 10.0, 3)
    assert lr.verdict == "calibrated", lr.verdict_reason
    assert e[0] <= 0.4 and e[1] <= 0.05, e
    assert "translation search" in lr.verdict_reason


@pytest.mark.parametrize(("deg", "draw"), [(0.0, 0), (2.0, 0)])
def test_dgp_surround_scene(model, dgp, deg, draw):
    _check(model, *dgp, deg, draw)
