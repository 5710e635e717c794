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

    # --- presets of real units --------------------------------------------------------------------------------------
    # Elevation tables from the vendors' datasheets and manuals as remembered (not copied from a calibration file): the
    # beam counts and the vertical fields of view are the datasheet values; the spacing within a block is approximate
    # (a real unit's per-laser table deviates by a few hundredths of a degree). Azimuth steps are at 10 Hz.

    @classmethod
    def hdl64(cls, azimuth_res_deg: float = 0.17, **kw: float) -> BeamPattern:
        """Velodyne HDL-64E (S2/S3, KITTI's LiDAR): 64 beams over +2°..-24.9° in two blocks of 32 lasers, the upper
        block at about 1/3° spacing (+2°..-8.33°) and the lower at about 1/2° (-8.83°..-24.9°); 120 m range,
        about 0.17° azimuth step at 10 Hz (datasheet: 26.9° vertical FOV, "~0.4°" vertical resolution)."""
        upper = np.linspace(2.0, -8.33, 32)
        lower = np.linspace(-8.83, -24.9, 32)
        return cls._preset(np.concatenate([upper, lower]), azimuth_res_deg, {"max_range_m": 120.0, **kw})

    @classmethod
    def hdl32(cls, azimuth_res_deg: float = 0.16, **kw: float) -> BeamPattern:
        """Velodyne HDL-32E (nuScenes' LiDAR): 32 beams uniform over -30.67°..+10.67° (1.33° spacing), 100 m range,
        about 0.16° azimuth step at 10 Hz (datasheet values; nuScenes runs it at 20 Hz, about 0.33°)."""
        return cls._preset(np.linspace(-30.67, 10.67, 32), azimuth_res_deg, {"max_range_m": 100.0, **kw})

    @classmethod
    def vlp16(cls, azimuth_res_deg: float = 0.2, **kw: float) -> BeamPattern:
        """Velodyne VLP-16 (Puck): 16 beams over ±15° at 2° spacing, 100 m range, 0.2° azimuth step at 10 Hz
        (datasheet values)."""
        return cls._preset(np.linspace(-15.0, 15.0, 16), azimuth_res_deg, {"max_range_m": 100.0, **kw})

    @classmethod
    def os1_64(cls, azimuth_res_deg: float = 360.0 / 2048, vertical_fov_deg: float = 33.2,
               **kw: float) -> BeamPattern:
        """Ouster OS1-64: 64 beams uniform over ±16.6° (the Gen 1 / Rev C datasheet's 33.2° vertical FOV, about
        0.53° spacing; pass ``vertical_fov_deg=45`` for the later Rev 6 units' ±22.5°), 2048 columns at 10 Hz,
        120 m range."""
        if not 0.0 < vertical_fov_deg < 180.0:
            raise BadInputError(f"vertical_fov_deg must be in (0, 180), got {vertical_fov_deg}")
        half = vertical_fov_deg / 2.0
        return cls._preset(np.linspace(-half, half, 64), azimuth_res_deg, {"max_range_m": 120.0, **kw})

    @classmethod
    def pandar64(cls, azimuth_res_deg: float = 0.2, **kw: float) -> BeamPattern:
        """Hesai Pandar64-like: 64 beams over -25°..+15° with a dense centre, 1/6° spacing from -6° to +2° (49 beams),
        five sparse beams above (about 3°, 5°, 8°, 11°, 15°) and ten below (-7°..-14° at 1°, then -19°, -25°);
        200 m range, 0.2° azimuth step at 10 Hz. Approximate: the layout of the user manual's table as
        remembered, not its exact angles."""
        top = [15.0, 11.0, 8.0, 5.0, 3.0]
        centre = np.linspace(2.0, -6.0, 49)
        bottom = [-7.0, -8.0, -9.0, -10.0, -11.0, -12.0, -13.0, -14.0, -19.0, -25.0]
        return cls._preset(np.concatenate([top, centre, bottom]), azimuth_res_deg, {"max_range_m": 200.0, **kw})

    @classmethod
    def _preset(cls, elev: np.ndarray, azimuth_res_deg: float, kw: dict) -> BeamPattern:
        # sorted ascending: the firing order within a column is by elevation anyway (calibbev.sim.lidar)
        return cls(elevations_deg=tuple(float(round(e, 4)) for e in np.sort(elev)), azimuth_res_deg=azimuth_res_deg,
                   **kw)

    @property
    def n_columns(self) -> int:
        return round(360.0 / self.azimuth_res_deg)

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)


#: Names of the beam-pattern presets (``BeamPattern.<name>()``), as domain randomisation draws them.
PRESETS = ("hdl64", "hdl32", "vlp16", "os1_64", "pandar64")


class HoodConfig(ConfigModel):
    """The ego vehicle's body as the cameras see it (the bonnet at the bottom of a forward camera, the boot in a
    rearward one): the rig-frame solid ``x0 <= x <= x1, y0 <= y <= y1, z0 <= z <= top(y)`` over the footprint of
    ``SimConfig.ego_box_m`` (x0, y0, z0, x1, y1 from it), whose top rises towards the centreline,
    ``top(y) = height_m + crown_m * (1 - ((y - y_mid) / half_width)²)``, so the image edge of the hood is curved.
    Each camera ray is intersected with the solid exactly (calibbev.sim.camera.intersect_ego_body), so the hood is
    right for any camera pose; the LiDARs never see it (their self hits in ``ego_box_m`` are dropped as before)."""

    model_config = _FROZEN

    # cameras that see the body; None: every camera of the rig (the geometry decides which see any of it), except a
    # camera whose centre the simplified solid contains (a grille or bumper camera): it sees no hood. A camera
    # named here that the solid contains is an error.
    cameras: tuple[str, ...] | None = None
    height_m: float = Field(1.05, gt=0.0, le=3.0)  # top of the body at its sides (rig frame z, m): bonnet height
    crown_m: float = Field(0.08, ge=0.0, le=0.5)  # how much higher the top is on the centreline (m)
    color: tuple[_Prob, _Prob, _Prob] = (0.045, 0.05, 0.06)  # linear RGB albedo of the paint (dark, as most are)
    highlight: _Prob = 0.35  # strength of the soft highlight: the sky's reflection (Fresnel) and a broad sun lobe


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
    # Realism options (docs/SIMULATOR.md, "Realism options and domain randomisation"); every one off by default, and
    # off renders bit-identically to a simulator without them.
    # vignetting strength s: a pixel's light is scaled by 1 - s + s cos⁴θ, θ its ray's angle to the optical axis
    # (the natural cos⁴ falloff of a lens, s = 1; real lenses are partly corrected, so s < 1)
    vignetting: _Prob = 0.0
    blur_sigma_px: float = Field(0.0, ge=0.0, le=10.0)  # Gaussian blur (defocus, lens softness) sigma in pixels
    motion_blur_px: float = Field(0.0, ge=0.0, le=50.0)  # horizontal box motion blur: its length in pixels
    hood: HoodConfig | None = None  # paint the ego vehicle's body where the cameras see it; None: not rendered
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
    # Realism options of the LiDARs, all off by default (a return is kept with the product of the three survival
    # probabilities, after the range noise is drawn, so the returns that survive are those of the run without them):
    glass_dropout: _Prob = 0.0  # probability that a return from glass (windows, car glass) is lost (passes through)
    range_dropout: _Prob = 0.0  # probability that a return at max_range_m is lost, rising as (range / max_range)²
    # probability that a return at grazing incidence (90°) is lost, rising as ((incidence - 60°) / 30°)² above 60°
    grazing_dropout: _Prob = 0.0
    # sigma of the log of a per-beam intensity gain (per-laser calibration differences of real units): each beam's
    # gain is exp(N(0, sigma)), fixed per (LiDAR id, beam_gain_seed), so the same beams are bright in every sweep
    beam_gain_jitter: float = Field(0.0, ge=0.0, le=1.0)
    beam_gain_seed: int = Field(0, ge=0)  # which "unit": another seed draws other per-beam gains for the same id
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

    @model_validator(mode="after")
    def _hood_fits_the_box(self) -> SimConfig:
        if self.hood is not None:
            x0, y0, z0, x1, y1, _ = self.ego_box_m
            if not (x0 < x1 and y0 < y1 and z0 < self.hood.height_m):
                raise ValueError(f"hood: the body spans the ego box's footprint from z_min to hood.height_m, so it "
                                 f"needs x_min < x_max, y_min < y_max and z_min < height_m; got ego_box_m "
                                 f"{self.ego_box_m} and height_m {self.hood.height_m}")
        return self

    def noiseless(self) -> SimConfig:
        """The same configuration with every source of randomness in the measurements switched off (image noise,
        exposure and white-balance jitter, range noise, dropout, glass, range and grazing dropout). The scene, the
        trajectory and the deterministic effects (vignetting, blur, hood, per-beam gains) are unchanged."""
        return self.replace(image_noise_std=0.0, exposure_jitter=0.0, white_balance_jitter=0.0, range_noise_m=0.0,
                            dropout=0.0, glass_dropout=0.0, range_dropout=0.0, grazing_dropout=0.0)

    def pattern_for(self, lidar_id: str) -> BeamPattern:
        return self.lidar_patterns.get(lidar_id, self.lidar)

    def to_dict(self) -> dict:
        """JSON-able form (for manifests): tuples as lists, nested configs as dicts."""
        return super().to_dict()
