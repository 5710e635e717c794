"""Synthetic surround-rig simulator: procedural streets seen by every camera and LiDAR of a rig (docs/SIMULATOR.md).

    from calibbev.sim import simulate, SimConfig
    for frame in simulate(rig, n_frames=20, seed=7):   # lazy, bit-identical per (rig, seed, config)
        ...
"""

from calibbev.sim.camera import CameraRender, render_camera
from calibbev.sim.config import BeamPattern, HoodConfig, SceneConfig, SimConfig
from calibbev.sim.jitter import jitter_rig
from calibbev.sim.lidar import LidarCast, cast_lidar
from calibbev.sim.preview import make_preview, write_preview
from calibbev.sim.randomise import randomised
from calibbev.sim.scene import StaticScene, StreetScene
from calibbev.sim.shards import JitterSpec, ShardDataset, write_shards
from calibbev.sim.simulate import render_frame, simulate

__all__ = [
    "BeamPattern", "CameraRender", "HoodConfig", "JitterSpec", "LidarCast", "SceneConfig", "ShardDataset",
    "SimConfig", "StaticScene", "StreetScene", "cast_lidar", "jitter_rig", "make_preview", "randomised",
    "render_camera", "render_frame", "simulate", "write_preview", "write_shards",
]
