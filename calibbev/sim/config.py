"""Configuration of the simulator: scene generation knobs, LiDAR beam patterns and the per-run :class:`SimConfig`."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator, model_validator

from calibbev.config_model import ConfigModel
from calibbev.errors import BadInputError

# Immutable (and, where every field is, hashable: BeamPattern keys the LiDAR's ray-table cache) validated configs.
_FROZEN = ConfigDict(**ConfigModel.model_config, frozen=True)
_Prob = Annotated[float, Field(ge=0.0, le=1.0)]
_NonNegative = Annotated[float, Field(ge=0.0)]
_Positive = Annotated[float, Field(gt=0.0)]
_Elevation = Annotated[float, Field(gt=-90.0, lt=90.0)]  # degrees, strictly between the poles


class SceneConfig(ConfigModel):
    """How dense and varied the procedural street is. Everything else about a scene comes from its seed."""

    model_config = _FROZEN

    block_m: float = Field(40.0, ge=10.0)  # static content is generated lazily, per seed, in blocks this long (m)
    building_prob: _Prob = 0.85  # probability that a lot holds a building (else a yard, wall or empty lot)
    parked_car_prob: _Prob = 0.55  # probability that a parking slot (6 m) holds a car, where the street has parking
    traffic_density: _Prob = 0.45  # probability that a traffic slot (22 m of a lane) holds a moving car
    lead_car_prob: _Prob = 0.6  # probability of a car driving ahead of the ego in its lane (and, again, behind it)
    tree_prob: _Prob = 0.6  # probability that a side of the street has a row of trees
    sign_rate: float = 1.2  # mean traffic signs per block and side
    pedestrian_rate: float = 1.0  # mean (static) pedestrians per block and side
    max_curve_amplitude_m: float = 6.0  # amplitude of the centreline's lateral sine (0 = straight streets)


class BeamPattern(ConfigModel):
    """A spinning LiDAR: one ray per (beam elevation, azimuth column).

    Columns are at azimuth ``-180° + k * azimuth_res_deg`` (k = 0..n_columns-1) in the LiDAR frame (x forward,
    y left, z up, azimuth counter-clockwise from x); elevations may be any table (non-uniform patterns included).
    """

    model_config = _FROZEN

    elevations_deg: tuple[_Elevation, ...]  # beam elevations, degrees above the LiDAR's xy-plane (at least one)
    azimuth_res_deg: float = Field(0.2, ge=0.01, le=10.0)  # column spacing; 360 / azimuth_res_deg columns
    min_range_m: _NonNegative = 0.5  # returns closer than this are dropped
    max_range_m: float = 100.0  # returns farther than this are dropped (must exceed min_range_m)

    @field_validator("elevations_deg")
    @classmethod
    def _some_beams(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v:
            raise ValueError("is empty: a pattern needs at least one beam")
        return v

    @model_validator(mode="after")
    def _ranges_ordered(self) -> BeamPattern:
        if not self.min_range_m < self.max_range_m:
            raise ValueError(f"needs min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")
        return self

    @classmethod
    def uniform(cls, beams: int = 32, lowest_deg: float = -30.0, highest_deg: float = 10.0,
                azimuth_res_deg: float = 0.2, **kw: float) -> BeamPattern:
        """``beams`` elevations evenly spaced from ``lowest_deg`` to ``highest_deg`` inclusive."""
        if beams < 1:
            raise BadInputError(f"beams must be >= 1, got {beams}")
        elev = np.linspace(lowest_deg, highest_deg, beams) if beams > 1 else np.array([lowest_deg])
        return cls(elevations_deg=tuple(float(e) for e in elev), azimuth_res_deg=azimuth_res_deg, **kw)

    @classmethod
    def dense_horizon(cls, beams: int = 64, lowest_deg: float = -25.0, highest_deg: float = 15.0,
                      azimuth_res_deg: float = 0.2, power: float = 2.0, **kw: float) -> BeamPattern:
        """Non-uniform table, denser near 0° (like most automotive LiDARs): ``e = sign(u) |u|^power`` scaled to the
        range, for ``u`` evenly spaced."""
        u = np.linspace(-1.0, 1.0, beams)
        e = np.sign(u) * np.abs(u) ** power
        elev = np.where(e < 0, -e * lowest_deg, e * highest_deg)
        return cls(elevations_deg=tuple(float(v) for v in np.unique(elev)), azimuth_res_deg=azimuth_res_deg, **kw)

    @property
    def n_columns(self) -> int:
        return round(360.0 / self.azimuth_res_deg)

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)


def _default_pattern() -> BeamPattern:
    return BeamPattern.uniform(32, -30.0, 10.0, 0.2)


class SimConfig(ConfigModel):
    """Everything about a simulated drive that is not the rig or the seed."""

    model_config = _FROZEN

    # --- time -------------------------------------------------------------------------------------------------------
    frame_rate_hz: float = Field(10.0, ge=0.1, le=1000.0)  # frames (LiDAR sweeps) per second
    start_time_ns: int = 1_700_000_000_000_000_000  # stamp of frame 0 (ns since the epoch)
    camera_offset_ns: int = 0  # camera stamp = LiDAR stamp + this; cameras are rendered at their own stamp
    # 'stamp': every camera fires at the sweep stamp (+ camera_offset_ns); 'azimuth': each camera fires as the
    # LiDAR's beam passes its optical axis during a sweep that ends at the stamp (from the seam behind the rig,
    # counter-clockwise), i.e. up to one sweep period before the stamp, as on surround rigs with triggered cameras
    camera_trigger: Literal["stamp", "azimuth"] = "stamp"
    # a rolling sweep: the LiDARs measure each sweep over one frame period while the rig moves, each azimuth column
    # from the rig's pose at the instant the beam passes it (the sweep ends at the stamp and starts behind the rig,
    # as 'azimuth' triggering assumes), and report each point in the LiDAR frame at its own instant (uncorrected)
    # with its time (LidarSweep.time_ns); off: every point measured at the stamp (calibbev.sim.lidar)
    rolling_sweep: bool = False
    # a rolling sweep is cast in sectors of consecutive columns, as many as keep every point within this of where
    # its own column's pose puts it (calibbev.sim.lidar.rolling_sectors)
    rolling_residual_m: _Positive = 0.01
    # --- ego motion -------------------------------------------------------------------------------------------------
    speed_mps: tuple[float, float] = (5.0, 12.0)  # range of the ego's mean speed (drawn per scene), 0 < lo <= hi <= 40
    # --- cameras ----------------------------------------------------------------------------------------------------
    image_noise_std: _NonNegative = 2.0  # Gaussian pixel noise, 8-bit units
    exposure_jitter: _NonNegative = 0.12  # sigma of the log exposure gain, drawn per camera and frame
    white_balance_jitter: _NonNegative = 0.04  # sigma of the per-channel gain, drawn per camera and frame
    camera_far_m: float = Field(150.0, gt=1.0)  # primitives farther than this are not drawn (fog hides the cut)
    # --- LiDARs -----------------------------------------------------------------------------------------------------
    lidar: BeamPattern = Field(default_factory=_default_pattern)  # beam pattern of every LiDAR ...
    lidar_patterns: dict[str, BeamPattern] = Field(default_factory=dict)  # ... unless overridden here by sensor id
    # sensor id -> that LiDAR's stamp minus the frame's (LiDARs that are not phase-locked to the first): it sweeps,
    # and is stamped and posed, that much later (|offset| < 1 s)
    lidar_offset_ns: dict[str, int] = Field(default_factory=dict)
    range_noise_m: _NonNegative = 0.02  # Gaussian sigma of the range noise (m)
    dropout: float = Field(0.03, ge=0.0, lt=1.0)  # probability that a return is lost
    intensity_scale: _Positive = 1.0  # intensity is in [0, intensity_scale] (1 like KITTI, 255 like nuScenes)
    intensity_falloff_m: _Positive = 60.0  # intensity = refl * |cos(incidence)| / (1 + (range / falloff)²) * scale
    # Rig-frame box (x_min, y_min, z_min, x_max, y_max, z_max): returns inside it are self-hits and dropped.
    ego_box_m: tuple[float, float, float, float, float, float] = (-1.2, -1.1, -0.5, 3.6, 1.1, 2.3)
    # --- output -----------------------------------------------------------------------------------------------------
    keep_depth: bool = False  # also put per-camera z-depth maps (H, W float32, inf = sky) in frame.meta["depth"]
    scene: SceneConfig = Field(default_factory=SceneConfig)  # procedural street knobs

    @field_validator("lidar_offset_ns")
    @classmethod
    def _lidar_offsets(cls, v: dict[str, int]) -> dict[str, int]:
        bad = {k: o for k, o in v.items() if abs(o) >= 1_000_000_000}
        if bad:
            raise ValueError(f"LiDAR offsets must be under 1 s, got {bad}")
        return v

    @field_validator("speed_mps")
    @classmethod
    def _speed_range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 < v[0] <= v[1] <= 40:
            raise ValueError(f"must be 0 < lo <= hi <= 40 m/s, got {v}")
        return v

    @field_validator("ego_box_m", mode="before")
    @classmethod
    def _six_values(cls, v: object) -> object:
        if isinstance(v, (list, tuple)) and len(v) != 6:
            raise ValueError(f"needs 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got {len(v)}")
        return v

    def noiseless(self) -> SimConfig:
        """The same configuration with every source of randomness in the measurements switched off (image noise,
        exposure and white-balance jitter, range noise, dropout). The scene and the trajectory are unchanged."""
        return self.replace(image_noise_std=0.0, exposure_jitter=0.0, white_balance_jitter=0.0, range_noise_m=0.0,
                            dropout=0.0)

    def pattern_for(self, lidar_id: str) -> BeamPattern:
        return self.lidar_patterns.get(lidar_id, self.lidar)

    def to_dict(self) -> dict:
        """JSON-able form (for manifests): tuples as lists, nested configs as dicts."""
        return super().to_dict()
