"""The data layer's configs on the shared config base: SyncOptions, McapLimits and DecodeLimits validate like every
ConfigModel (BadInputError naming the field, validated copies, JSON form); the limits are frozen."""

from __future__ import annotations

import pytest

from calibbev.config_model import ConfigModel
from calibbev.data.files import DEFAULT_LIMITS as FILE_LIMITS
from calibbev.data.files import DecodeLimits
from calibbev.data.mcap_decode import DEFAULT_LIMITS as MCAP_LIMITS
from calibbev.data.mcap_decode import McapLimits
from calibbev.data.mcap_sync import SyncOptions
from calibbev.errors import BadInputError


def test_sync_options_defaults_and_json_form():
    o = SyncOptions()
    assert isinstance(o, ConfigModel)
    assert (o.tolerance_ns, o.required_cameras, o.stamp_source, o.max_pending_sweeps, o.max_buffered) == (
        None, None, "header", 16, 64)  # None: pairing by the sweep timing estimated from the log
    assert (o.allow_partial, o.sweep_stamp, o.warmup_sweeps) == (True, "auto", 5)
    p = SyncOptions(required_cameras=["cam_a", "cam_b"], start_ns=10, end_ns=20, max_frames=0)
    assert p.required_cameras == ("cam_a", "cam_b")  # a list is accepted and stored as a tuple
    assert p.to_dict()["required_cameras"] == ["cam_a", "cam_b"]
    assert SyncOptions.from_dict(p.to_dict()) == p


@pytest.mark.parametrize("kw,match", [
    ({"tolerance_ns": -1}, r"tolerance_ns: .*greater than or equal to 0"),
    ({"max_frames": -1}, r"max_frames: .*greater than or equal to 0"),
    ({"start_ns": 5, "end_ns": 3}, r"end_ns: end_ns 3 is before start_ns 5"),
    ({"stamp_source": "pts"}, r"stamp_source: .*'header' or 'log_time'"),
    ({"max_pending_sweeps": 0}, r"max_pending_sweeps: .*greater than or equal to 1"),
    ({"max_buffered": 0}, r"max_buffered: .*greater than or equal to 1"),
    ({"required_cameras": "cam_a"}, r"required_cameras"),  # a string is not a list of camera ids
    ({"tolerance": 5}, r"tolerance"),  # a typo is an error, not ignored
])
def test_sync_options_refuse_bad_values_naming_the_field(kw, match):
    with pytest.raises(BadInputError, match=match):
        SyncOptions(**kw)


def test_sync_options_assignment_and_copies_are_validated():
    o = SyncOptions(start_ns=0, end_ns=10)
    with pytest.raises(BadInputError, match="end_ns -1 is before start_ns 0"):
        o.end_ns = -1
    with pytest.raises(BadInputError, match="end_ns 10 is before start_ns 11"):
        o.start_ns = 11
    assert (o.start_ns, o.end_ns) == (0, 10)  # a refused assignment leaves the old values
    o.end_ns = 0  # an empty window is allowed
    with pytest.raises(BadInputError, match="tolerance_ns"):
        o.replace(tolerance_ns=-5)
    assert o.replace(max_frames=3).max_frames == 3 and o.max_frames is None


@pytest.mark.parametrize("cls,default", [(McapLimits, MCAP_LIMITS), (DecodeLimits, FILE_LIMITS)])
def test_limits_are_frozen_positive_config_models(cls, default):
    assert isinstance(default, ConfigModel) and default == cls()
    with pytest.raises(BadInputError, match="max_points"):
        default.max_points = 1  # frozen: the shared defaults cannot be changed in place
    assert default.max_points == cls().max_points
    smaller = default.replace(max_points=10)
    assert smaller.max_points == 10 and smaller != default and hash(smaller) == hash(cls(max_points=10))
    for bad in (0, -1, "many"):
        with pytest.raises(BadInputError, match="max_points"):
            cls(max_points=bad)
    with pytest.raises(BadInputError, match="max_nothing"):
        cls(max_nothing=1)
    assert cls.from_dict(smaller.to_dict()) == smaller
