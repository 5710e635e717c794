"""Labelled samples for training and evaluation: a frame with a ground-truth rig, preprocessed (random or centre
crop), its points sampled, and its LiDAR perturbed by a protocol (planar360, sixdof, drift, mix)."""

from __future__ import annotations

import numpy as np

from calibbev.data.frame import Frame
from calibbev.data.perturb import sample_perturbations
from calibbev.data.preprocess import CROP_PRESETS, CropSpec, crop_for_image, preprocess_frame
from calibbev.data.specs import parse_data_spec
from calibbev.errors import BadInputError
from calibbev.model.inputs import ModelSample, make_training_sample, select_cameras
from calibbev.train_config import TrainConfig


def crop_for(cfg: TrainConfig, frame: Frame) -> CropSpec:
    """The crop inference will use on this frame's images (:func:`calibbev.data.preprocess.crop_for_image`): the crop
    preset of the data kind (``crop`` overrides it) where it yields the model's input size and the image covers it,
    else one derived from the image size. Every frame of a mixed set (``real_data``) is cropped as the checkpoint's
    inference will crop it."""
    name = cfg.crop or parse_data_spec(cfg.data).kind
    if cfg.crop and cfg.crop not in CROP_PRESETS:
        raise BadInputError(f"unknown crop preset {cfg.crop!r}; expected one of {', '.join(CROP_PRESETS)}")
    img = next(iter(frame.images.values()))
    H, W = cfg.model.image_size
    return crop_for_image(name, (H, W), img.width, img.height)


def sample_rng(seed: int, epoch: int, index: int, salt: int = 0) -> np.random.Generator:
    """The generator of one training draw: depends only on (seed, epoch, index), so resumed runs draw the same."""
    return np.random.default_rng([seed, salt, epoch, index])


def build_sample(frame: Frame, cfg: TrainConfig, protocol: str, rng: np.random.Generator, mode: str,
                 lidar_id: str | None = None, mix_weights: dict[str, float] | None = None) -> ModelSample:
    """Preprocess a frame (random or centre crop), sample points, perturb the LiDAR by the protocol."""
    rig = frame.gt_rig
    if rig is None:
        raise BadInputError(f"frame {frame.index} has no ground-truth rig; training and evaluation need one")
    lidars = [s.id for s in rig.lidars if s.id in frame.clouds]
    if not lidars:
        raise BadInputError(f"frame {frame.index} has no LiDAR sweep")
    lid = lidar_id or lidars[int(rng.integers(len(lidars)))]
    pf = preprocess_frame(frame, rig, crop_for(cfg, frame), cfg.model.points.num_points, mode=mode, rng=rng,
                          lidar_ids=[lid])
    P = sample_perturbations(protocol, 1, rng, mix_weights)[0]
    sample = make_training_sample(pf, lid, P)
    nc = len(sample.camera_ids)
    if mode == "random" and nc > 1 and rng.random() < cfg.camera_dropout:
        # Camera dropout: the model also learns to work from fewer cameras (rigs with fewer cameras, the engine's
        # per-camera estimates). The volume placement stays that of the whole rig.
        k = int(rng.integers(1, nc))
        sample = select_cameras(sample, sorted(rng.choice(nc, size=k, replace=False).tolist()))
    return sample
