"""Configuration of the simulator: scene generation knobs, LiDAR beam patterns and the per-run :class:`SimConfig`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from calibbev.errors import BadInputError


@dataclass(frozen=True)
class SceneConfig:
    """How dense and varied the procedural street is. Everything else about a scene comes from its seed."""

    block_m: float = 40.0  # static content is generated in blocks of this length along the street (lazily, per seed)
    building_prob: float = 0.85  # probability that a lot holds a building (else a yard, wall or empty lot)
    parked_car_prob: float = 0.55  # probability that a parking slot (6 m) holds a car, where the street has parking
    traffic_density: float = 0.45  # probability that a traffic slot (22 m of a lane) holds a moving car
    lead_car_prob: float = 0.6  # probability of a car driving ahead of the ego in its lane (and, again, behind it)
    tree_prob: float = 0.6  # probability that a side of the street has a row of trees
    sign_rate: float = 1.2  # mean traffic signs per block and side
    pedestrian_rate: float = 1.0  # mean (static) pedestrians per block and side
    max_curve_amplitude_m: float = 6.0  # amplitude of the centreline's lateral sine (0 = straight streets)

    def __post_init__(self) -> None:
        if self.block_m < 10:
            raise BadInputError(f"SceneConfig.block_m must be >= 10 m, got {self.block_m}")
        for name in ("building_prob", "parked_car_prob", "traffic_density", "lead_car_prob", "tree_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise BadInputError(f"SceneConfig.{name} must be in [0, 1], got {v}")


@dataclass(frozen=True)
class BeamPattern:
    """A spinning LiDAR: one ray per (beam elevation, azimuth column).

    Columns are at azimuth ``-180° + k * azimuth_res_deg`` (k = 0..n_columns-1) in the LiDAR frame (x forward,
    y left, z up, azimuth counter-clockwise from x); elevations may be any table (non-uniform patterns included).
    """

    elevations_deg: tuple[float, ...]  # beam elevations, degrees above the LiDAR's xy-plane
    azimuth_res_deg: float = 0.2  # column spacing; 360 / azimuth_res_deg columns
    min_range_m: float = 0.5  # returns closer than this are dropped
    max_range_m: float = 100.0  # returns farther than this are dropped

    def __post_init__(self) -> None:
        if not self.elevations_deg:
            raise BadInputError("BeamPattern.elevations_deg is empty")
        if any(not -90 < e < 90 for e in self.elevations_deg):
            raise BadInputError(f"BeamPattern elevations must be in (-90, 90) degrees, got {self.elevations_deg}")
        if not 0.01 <= self.azimuth_res_deg <= 10:
            raise BadInputError(f"BeamPattern.azimuth_res_deg must be in [0.01, 10], got {self.azimuth_res_deg}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise BadInputError(f"BeamPattern needs 0 <= min_range_m < max_range_m, got {self.min_range_m}, "
                                f"{self.max_range_m}")

    @classmethod
    def uniform(cls, beams: int = 32, lowest_deg: float = -30.0, highest_deg: float = 10.0,
                azimuth_res_deg: float = 0.2, **kw: float) -> BeamPattern:
        """``beams`` elevations evenly spaced from ``lowest_deg`` to ``highest_deg`` inclusive."""
        if beams < 1:
            raise BadInputError(f"beams must be >= 1, got {beams}")
        elev = np.linspace(lowest_deg, highest_deg, beams) if beams > 1 else np.array([lowest_deg])
        return cls(tuple(float(e) for e in elev), azimuth_res_deg, **kw)

    @classmethod
    def dense_horizon(cls, beams: int = 64, lowest_deg: float = -25.0, highest_deg: float = 15.0,
                      azimuth_res_deg: float = 0.2, power: float = 2.0, **kw: float) -> BeamPattern:
        """Non-uniform table, denser near 0° (like most automotive LiDARs): ``e = sign(u) |u|^power`` scaled to the
        range, for ``u`` evenly spaced."""
        u = np.linspace(-1.0, 1.0, beams)
        e = np.sign(u) * np.abs(u) ** power
        elev = np.where(e < 0, -e * lowest_deg, e * highest_deg)
        return cls(tuple(float(v) for v in np.unique(elev)), azimuth_res_deg, **kw)

    @property
    def n_columns(self) -> int:
        return round(360.0 / self.azimuth_res_deg)

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)


def _default_pattern() -> BeamPattern:
    return BeamPattern.uniform(32, -30.0, 10.0, 0.2)


@dataclass(frozen=True)
class SimConfig:
    """Everything about a simulated drive that is not the rig or the seed."""

    # --- time -------------------------------------------------------------------------------------------------------
    frame_rate_hz: float = 10.0  # frames (LiDAR sweeps) per second
    start_time_ns: int = 1_700_000_000_000_000_000  # stamp of frame 0 (ns since the epoch)
    camera_offset_ns: int = 0  # camera stamp = LiDAR stamp + this; cameras are rendered at their own stamp
    # --- ego motion -------------------------------------------------------------------------------------------------
    speed_mps: tuple[float, float] = (5.0, 12.0)  # range of the ego's mean speed (drawn per scene)
    # --- cameras ----------------------------------------------------------------------------------------------------
    image_noise_std: float = 2.0  # Gaussian pixel noise, 8-bit units
    exposure_jitter: float = 0.12  # sigma of the log exposure gain, drawn per camera and frame
    white_balance_jitter: float = 0.04  # sigma of the per-channel gain, drawn per camera and frame
    camera_far_m: float = 150.0  # primitives farther than this are not drawn (fog hides the cut)
    # --- LiDARs -----------------------------------------------------------------------------------------------------
    lidar: BeamPattern = field(default_factory=_default_pattern)  # beam pattern of every LiDAR ...
    lidar_patterns: dict[str, BeamPattern] = field(default_factory=dict)  # ... unless overridden here by sensor id
    range_noise_m: float = 0.02  # Gaussian sigma of the range noise (m)
    dropout: float = 0.03  # probability that a return is lost
    intensity_scale: float = 1.0  # intensity is in [0, intensity_scale] (1 like KITTI, 255 like nuScenes)
    intensity_falloff_m: float = 60.0  # intensity = refl * |cos(incidence)| / (1 + (range / falloff)²) * scale
    # Rig-frame box (x_min, y_min, z_min, x_max, y_max, z_max): returns inside it are self-hits and dropped.
    ego_box_m: tuple[float, float, float, float, float, float] = (-1.2, -1.1, -0.5, 3.6, 1.1, 2.3)
    # --- output -----------------------------------------------------------------------------------------------------
    keep_depth: bool = False  # also put per-camera z-depth maps (H, W float32, inf = sky) in frame.meta["depth"]
    scene: SceneConfig = field(default_factory=SceneConfig)  # procedural street knobs

    def __post_init__(self) -> None:
        if not 0.1 <= self.frame_rate_hz <= 1000:
            raise BadInputError(f"SimConfig.frame_rate_hz must be in [0.1, 1000], got {self.frame_rate_hz}")
        if not 0 < self.speed_mps[0] <= self.speed_mps[1] <= 40:
            raise BadInputError(f"SimConfig.speed_mps must be 0 < lo <= hi <= 40 m/s, got {self.speed_mps}")
        if self.image_noise_std < 0 or self.exposure_jitter < 0 or self.white_balance_jitter < 0:
            raise BadInputError("SimConfig noise / jitter values must be >= 0")
        if self.range_noise_m < 0 or not 0.0 <= self.dropout < 1.0:
            raise BadInputError(f"SimConfig needs range_noise_m >= 0 and 0 <= dropout < 1, got "
                                f"{self.range_noise_m}, {self.dropout}")
        if self.camera_far_m <= 1 or self.intensity_scale <= 0 or self.intensity_falloff_m <= 0:
            raise BadInputError("SimConfig.camera_far_m, intensity_scale and intensity_falloff_m must be positive")
        if len(self.ego_box_m) != 6:
            raise BadInputError(f"SimConfig.ego_box_m needs 6 values, got {len(self.ego_box_m)}")

    def noiseless(self) -> SimConfig:
        """The same configuration with every source of randomness in the measurements switched off (image noise,
        exposure and white-balance jitter, range noise, dropout). The scene and the trajectory are unchanged."""
        return dataclasses.replace(self, image_noise_std=0.0, exposure_jitter=0.0, white_balance_jitter=0.0,
                                   range_noise_m=0.0, dropout=0.0)

    def pattern_for(self, lidar_id: str) -> BeamPattern:
        return self.lidar_patterns.get(lidar_id, self.lidar)

    def to_dict(self) -> dict:
        """JSON-able form (for manifests)."""
        return dataclasses.asdict(self)
