"""The real Ouster OS1-64 MCAP (ROS 1 encoding, read through mcap-ros1-support): inventory, PointCloud2 decoding of
a 64x2048 organised cloud with point_step 48, the tf tree, and the drafted LiDAR-only rig."""

from __future__ import annotations

import numpy as np
import pytest

from calibbev.data.mcap_decode import ROS_POINTFIELD_TYPES
from calibbev.data.mcap_frames import McapFrameSource
from calibbev.data.mcap_log import open_log

pytestmark = pytest.mark.realdata

REL = "ouster_os1_mcap_pointcloudset/test.mcap"


@pytest.fixture(scope="module")
def path(real_data):
    p = real_data / REL
    if not p.exists():
        pytest.skip(f"{p} is absent")
    return p


def test_inventory_from_summary(path):
    inv = open_log(path).inventory()
    assert inv.summary_present and inv.complete and inv.profile == "ros1"
    by = {t.name: t for t in inv.topics}
    assert by["/os1_cloud_node/points"].count == 2 and by["/os1_cloud_node/points"].kind == "cloud"
    assert by["/os1_cloud_node/points"].schema == "sensor_msgs/PointCloud2"
    assert {t.message_encoding for t in inv.topics} == {"ros1"}
    assert by["/tf_static"].count == 1 and by["/os1_node/lidar_packets"].count == 206
    assert inv.message_count == 273 and len(by) == 10  # /rosout has two channels, merged here
    assert (inv.end_ns - inv.start_ns) / 1e9 == pytest.approx(0.183, abs=0.001)


def test_pointcloud_decoding_matches_an_independent_view(path):
    """Points from the decoder equal a direct numpy view of the message bytes (x, y, z, intensity at 0/4/8/16)."""
    from mcap.reader import make_reader
    from mcap_ros1.decoder import DecoderFactory

    with open(path, "rb") as f:
        raw = [d for _, _, _, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/os1_cloud_node/points"], log_time_order=False)]
    clouds = [d for _, ch, _, d in open_log(path).iter_decoded({"/os1_cloud_node/points"})]
    assert len(raw) == len(clouds) == 2
    for r, c in zip(raw, clouds, strict=True):
        assert (r.height, r.width, r.point_step) == (64, 2048, 48)
        assert {f.name: ROS_POINTFIELD_TYPES[f.datatype] for f in r.fields}["reflectivity"] == "u2"
        dt = np.dtype({"names": ["x", "y", "z", "i"], "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 16],
                       "itemsize": 48})
        a = np.frombuffer(r.data, dt)
        ref = np.stack([a["x"], a["y"], a["z"], a["i"]], 1)
        ref = ref[~(ref[:, :3] == 0).all(1)]  # Ouster marks "no return" with (0, 0, 0)
        pts = c.points()
        np.testing.assert_array_equal(pts, ref)
        assert c.n_origin == 64 * 2048 - len(ref) and c.n_nonfinite == 0
        rng = np.linalg.norm(pts[:, :3], axis=1)
        assert 40_000 < len(pts) < 64 * 2048
        assert rng.min() > 0.3 and rng.max() < 120  # an OS1-64 sees 0.3 m .. 120 m
        assert pts[:, 3].min() >= 0 and pts[:, 3].max() > 10
        assert c.frame_id == "os1_lidar" and c.stamp_ns // 10**9 == 1588075038


def test_drafted_rig_and_frames(path):
    src = McapFrameSource(path)  # no camera info in this log: a LiDAR-only rig from /tf_static
    rig = src.rig
    assert rig.base_frame == "os1_sensor" and [s.id for s in rig.lidars] == ["os1_cloud_node"]
    assert rig.cameras == []
    T = rig.base_T("os1_cloud_node")
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.03618], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-9)  # q = (x0, y0, z1, w0)
    frames = list(src)
    assert len(frames) == 2
    assert frames[0].timestamp_ns < frames[1].timestamp_ns
    assert (frames[1].timestamp_ns - frames[0].timestamp_ns) / 1e6 == pytest.approx(99.1, abs=1)  # 10 Hz
    assert src.sync_report.points_dropped["origin"] > 100_000
