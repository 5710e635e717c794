"""Job options are the engine's: the request fields are derived from CalibrationOptions / TimeWindow / SyncOptions /
FolderSource (no restated defaults or limits), and a stored job row parses back into the same model."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from calibbev.data.files import DecodeLimits
from calibbev.data.mcap_decode import McapLimits
from calibbev.data.mcap_sync import SyncOptions
from calibbev.engine import CalibrationOptions, FolderSource, McapSource, TimeWindow
from service.schemas.jobs import ENGINE_FIELDS, FramesJobOptions, JobCreate, JobOptions, stored_options

DERIVED = {JobOptions: {**dict.fromkeys(ENGINE_FIELDS, CalibrationOptions), "start_ns": TimeWindow,
                        "end_ns": TimeWindow, "tolerance_ns": SyncOptions, "odometry_frame": SyncOptions},
           FramesJobOptions: {**dict.fromkeys(ENGINE_FIELDS, CalibrationOptions), "point_fields": FolderSource}}


@pytest.mark.parametrize("model", list(DERIVED))
def test_request_fields_are_the_library_fields(model):
    assert set(model.model_fields) == set(DERIVED[model])
    for name, source in DERIVED[model].items():
        mine, theirs = model.model_fields[name], source.model_fields[name]
        assert mine.annotation == theirs.annotation, name
        assert mine.default == theirs.default, name
        assert mine.metadata == theirs.metadata, name  # the same limits (ge, le, length...)


def test_null_means_the_default_and_limits_still_hold():
    j = JobCreate.model_validate({"upload_id": "upl_x", "rig_id": "r", "max_frames": None, "tolerance_ns": None,
                                  "refine": None, "start_ns": None})
    assert (j.max_frames, j.tolerance_ns, j.refine, j.start_ns) == (50, None, True, None)  # None: sweep timing
    assert "max_frames" not in j.model_fields_set  # so the server's own cap applies
    for bad in ({"max_frames": 0}, {"max_frames": 100_001}, {"tolerance_ns": -1}, {"odometry_frame": ""},
                {"start_ns": 5, "end_ns": 5}, {"lidar_ids": []}, {"surprise": 1}, {"camera_stamps": "maybe"}):
        with pytest.raises(ValidationError):
            JobOptions.model_validate(bad)
    with pytest.raises(ValidationError):
        FramesJobOptions.model_validate({"point_fields": 3})


def test_a_stored_row_parses_back_into_the_same_model_and_the_engine_options(tmp_path):
    opts = JobOptions(lidar_ids=["lidar_top"], max_frames=12, start_ns=10, end_ns=20, refine=False,
                      tolerance_ns=30_000_000, odometry_frame="odom", camera_stamps="trusted")
    row = opts.model_dump(mode="json")
    again = stored_options("upload", row)
    assert again == opts
    assert again.calibration_options() == CalibrationOptions(lidar_ids=["lidar_top"], max_frames=12, refine=False,
                                                             camera_stamps="trusted")
    spec = again.source_spec(tmp_path / "log.mcap", McapLimits(max_points=10))
    assert isinstance(spec, McapSource)
    assert (spec.window.start_ns, spec.window.end_ns, spec.sync.tolerance_ns) == (10, 20, 30_000_000)
    assert spec.sync.odometry_frame == "odom"
    assert spec.limits.max_points == 10 and spec.sync.start_ns is None  # the window is given once
    # rows written before the options were derived hold nulls for unset fields: they mean the defaults
    old = stored_options("upload", {"lidar_ids": None, "max_frames": 5, "start_ns": None, "end_ns": None,
                                    "refine": True, "tolerance_ns": None})
    assert old.tolerance_ns == SyncOptions().tolerance_ns and old.max_frames == 5
    assert old.camera_stamps == "auto"  # rows from before the option: the engine's default
    frames = stored_options("frames", {"max_frames": 3, "point_fields": 5, "lidar_ids": None, "refine": True})
    assert isinstance(frames, FramesJobOptions)
    folder = frames.source_spec(tmp_path, DecodeLimits(max_points=9))
    assert isinstance(folder, FolderSource) and folder.point_fields == 5 and folder.limits.max_points == 9
