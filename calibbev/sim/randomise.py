"""Domain randomisation: a :class:`~calibbev.sim.config.SimConfig` drawn per drive, so that a network trained on the
simulator sees many cameras and LiDARs rather than one (issue 17: the sim-to-real gap).

:func:`randomised` keeps everything of the base configuration that describes the drive or the output (time, ego
motion, scene, ego box, per-id LiDAR patterns, LiDAR offsets, ``keep_depth``) and redraws the measurement model:

* the default beam pattern: one of the presets of real units (:data:`calibbev.sim.config.PRESETS`);
* cameras: vignetting, Gaussian and motion blur, the ego's hood (on or off, its height, crown and paint), exposure and
  white-balance jitter levels, pixel noise;
* LiDARs: range noise, dropout, glass, range and grazing dropout, per-beam gains (a new "unit" per drive) and the
  intensity scale (the base's, times up to ±30 %) and falloff;
* timing: cameras that fire at the sweep's stamp or as the beam passes them (``camera_trigger``), and snapshot or
  rolling sweeps (``rolling_sweep``), as real surround rigs do; the network then learns the points as a LiDAR gives
  them with images taken at other instants (``CalibrationOptions.network_points = "measured"``).

The ranges (:data:`RANGES`) are what real logs span, roughly: from a sharp, flat, well-exposed camera to a soft one
with strong falloff; from an almost noiseless LiDAR to one that loses most glass and far returns.
"""

from __future__ import annotations

import math

import numpy as np

from calibbev.errors import BadInputError
from calibbev.sim.config import PRESETS, BeamPattern, HoodConfig, SimConfig

#: ``field: (low, high)`` of the uniform draws; the probability that an optional effect is on is in :data:`P_ON`.
RANGES: dict[str, tuple[float, float]] = {
    "vignetting": (0.1, 0.7),
    "blur_sigma_px": (0.3, 1.5),
    "motion_blur_px": (1.5, 6.0),
    "exposure_jitter": (0.04, 0.3),
    "white_balance_jitter": (0.01, 0.08),
    "image_noise_std": (0.5, 5.0),
    "range_noise_m": (0.005, 0.04),
    "dropout": (0.0, 0.08),
    "glass_dropout": (0.3, 0.95),
    "range_dropout": (0.0, 0.5),
    "grazing_dropout": (0.0, 0.6),
    "beam_gain_jitter": (0.02, 0.25),
    "intensity_gain": (0.7, 1.3),  # multiplies the base's intensity_scale
    "intensity_falloff_m": (40.0, 90.0),
    "hood_height_m": (0.85, 1.15),
    "hood_crown_m": (0.02, 0.1),
    "hood_highlight": (0.2, 0.6),
}
#: Probability that an optional effect is on in a drive (otherwise it is at its 'off' value).
P_ON: dict[str, float] = {"vignetting": 0.7, "blur_sigma_px": 0.6, "motion_blur_px": 0.3, "hood": 0.5,
                          "glass_dropout": 0.8, "range_dropout": 0.7, "grazing_dropout": 0.7,
                          "azimuth_trigger": 0.5, "rolling_sweep": 0.5}
# Dark paints (linear RGB): black, graphite, navy, dark red, dark green, silver-grey; a hood seen from the cabin is
# mostly in shadow and reflection, so even a light car's looks dark.
_PAINTS = ((0.02, 0.02, 0.025), (0.06, 0.065, 0.07), (0.02, 0.03, 0.08), (0.09, 0.015, 0.02), (0.02, 0.06, 0.035),
           (0.16, 0.165, 0.17))


def randomised(base: SimConfig, rng: np.random.Generator) -> SimConfig:
    """A validated copy of ``base`` with its measurement model drawn from ``rng`` (module docstring).

    The same generator state gives the same configuration; the number of values drawn does not depend on which
    effects come out on, so a drive's draw never shifts the next one's when a caller shares one generator.
    """
    if not isinstance(base, SimConfig):
        raise BadInputError(f"randomised: base must be a SimConfig, got {type(base).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise BadInputError(f"randomised: rng must be a numpy Generator, got {type(rng).__name__}")

    def uni(name: str) -> float:
        lo, hi = RANGES[name]
        return float(rng.uniform(lo, hi))

    def maybe(name: str) -> float:
        on = rng.random() < P_ON[name]
        v = uni(name)  # drawn either way, so the stream's length is fixed
        return v if on else 0.0

    preset = PRESETS[int(rng.integers(len(PRESETS)))]
    pattern: BeamPattern = getattr(BeamPattern, preset)()
    hood_on = rng.random() < P_ON["hood"]
    hood = HoodConfig(height_m=uni("hood_height_m"), crown_m=uni("hood_crown_m"),
                      color=_PAINTS[int(rng.integers(len(_PAINTS)))], highlight=uni("hood_highlight"))
    lo, hi = RANGES["intensity_gain"]
    intensity_gain = math.exp(float(rng.uniform(math.log(lo), math.log(hi))))
    azimuth = rng.random() < P_ON["azimuth_trigger"]
    rolling = rng.random() < P_ON["rolling_sweep"]
    return base.replace(
        lidar=pattern,
        vignetting=maybe("vignetting"),
        blur_sigma_px=maybe("blur_sigma_px"),
        motion_blur_px=maybe("motion_blur_px"),
        hood=hood if hood_on else None,
        exposure_jitter=uni("exposure_jitter"),
        white_balance_jitter=uni("white_balance_jitter"),
        image_noise_std=uni("image_noise_std"),
        range_noise_m=uni("range_noise_m"),
        dropout=uni("dropout"),
        glass_dropout=maybe("glass_dropout"),
        range_dropout=maybe("range_dropout"),
        grazing_dropout=maybe("grazing_dropout"),
        beam_gain_jitter=uni("beam_gain_jitter"),
        beam_gain_seed=int(rng.integers(2**31)),
        intensity_scale=base.intensity_scale * intensity_gain,
        intensity_falloff_m=uni("intensity_falloff_m"),
        camera_trigger="azimuth" if azimuth else "stamp",
        rolling_sweep=rolling,
    )


__all__ = ["P_ON", "RANGES", "randomised"]
