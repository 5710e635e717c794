"""The two-stage CalibBEV network, multi-camera.

Frames: the batch gives LiDAR points in the **rig** frame, already moved by the initial guess
(``xyz_rig = rig_T_lidar_init @ xyz_lidar``), cameras as ``rig_T_cam`` with intrinsics of the input images, and the
volume placement ``vol_T_rig``. The network works in the volume frame and predicts the correction ``Δ_vol`` with
``vol_T_lidar = Δ_vol @ vol_T_lidar_init``; :attr:`CalibOutput.delta_rig` is the same correction in the rig frame,
``rig_T_lidar = delta_rig @ rig_T_lidar_init``.

Stages (:meth:`CalibBEV.set_stage`): ``implicit`` trains encoders, fusion, the first decoder and heads (Δ = Δ_coarse);
``explicit`` freezes all of that and trains only the second decoder and heads, which see the LiDAR volume warped by
Δ_coarse (Δ = Δ_fine @ Δ_coarse).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from calibbev.errors import BadInputError, ShapeError
from calibbev.geometry import se3_inverse, transform_points
from calibbev.model.bev import AlignmentDecoder, Fusion, pose_from_head, volume_to_bev
from calibbev.model.config import ModelConfig
from calibbev.model.image_encoder import ImageEncoder, load_torchvision_resnet
from calibbev.model.point_encoder import PointEncoder
from calibbev.model.volume import VoxelGrid, lift_images, scatter_points, warp_volume

STAGES = ("implicit", "explicit")


def _fp32(ref: torch.Tensor) -> torch.autocast:
    """Disable autocast for geometry (projections, voxel indices, pose decoding), which bf16 would ruin."""
    return torch.autocast(device_type=ref.device.type, enabled=False)


@dataclass
class CalibBatch:
    """Network input. ``B`` frames, ``NC`` camera slots (``cam_mask`` marks the real ones), ``P`` points."""

    images: torch.Tensor  # B, NC, 3, H, W float in [0, 1]
    K: torch.Tensor  # B, NC, 3, 3 intrinsics of the (preprocessed) input images
    rig_T_cam: torch.Tensor  # B, NC, 4, 4
    cam_mask: torch.Tensor  # B, NC bool
    points: torch.Tensor  # B, P, 4: x, y, z in the rig frame (moved by the initial guess), intensity
    vol_T_rig: torch.Tensor  # B, 4, 4
    point_mask: torch.Tensor | None = None  # B, P bool (False = padding)

    def check(self) -> None:
        if self.images.dim() != 5 or self.images.shape[2] != 3:
            raise ShapeError(f"images must be (B, NC, 3, H, W), got {tuple(self.images.shape)}")
        B, NC = self.images.shape[:2]
        expect = {"K": (B, NC, 3, 3), "rig_T_cam": (B, NC, 4, 4), "cam_mask": (B, NC), "vol_T_rig": (B, 4, 4)}
        for name, shape in expect.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ShapeError(f"{name} must be {shape} for images {tuple(self.images.shape)}, got {got}")
        if self.points.dim() != 3 or self.points.shape[0] != B or self.points.shape[2] != 4:
            raise ShapeError(f"points must be ({B}, P, 4), got {tuple(self.points.shape)}")
        if self.point_mask is not None and tuple(self.point_mask.shape) != tuple(self.points.shape[:2]):
            raise ShapeError(f"point_mask must be {tuple(self.points.shape[:2])}, got {tuple(self.point_mask.shape)}")
        if not bool(self.cam_mask.any(dim=1).all()):
            raise BadInputError("every frame of the batch needs at least one camera (cam_mask is all False)")

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> CalibBatch:
        def mv(x: torch.Tensor | None, floating: bool) -> torch.Tensor | None:
            if x is None:
                return None
            return x.to(device=device, dtype=dtype) if floating and dtype is not None else x.to(device)

        return CalibBatch(mv(self.images, True), mv(self.K, True), mv(self.rig_T_cam, True),  # type: ignore[arg-type]
                          mv(self.cam_mask, False), mv(self.points, True), mv(self.vol_T_rig, True),  # type: ignore[arg-type]
                          mv(self.point_mask, False))


@dataclass
class CalibOutput:
    delta_coarse: torch.Tensor  # B, 4, 4 (volume frame)
    delta_fine: torch.Tensor  # B, 4, 4 (identity in the implicit stage)
    delta: torch.Tensor  # B, 4, 4 = delta_fine @ delta_coarse
    delta_rig: torch.Tensor  # B, 4, 4: rig_T_lidar = delta_rig @ rig_T_lidar_init
    t_coarse: torch.Tensor  # B, 3 raw head outputs (metres)
    sc_coarse: torch.Tensor  # B, 6
    t_fine: torch.Tensor | None  # B, 3 (None in the implicit stage)
    sc_fine: torch.Tensor | None  # B, 6
    coverage: torch.Tensor  # B, NC: share of voxels each camera sees
    f_rgb: torch.Tensor  # B, NC, C_rgb, h, w pixel features (CLIP loss, diagnostics)
    f_pts: torch.Tensor  # B, P, C_pts point features
    extras: dict[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class _Encoded:
    """What the explicit stage (and test-time refinement) needs from one forward pass."""

    bev_rgb: torch.Tensor  # B, C·Y, Z, X
    vol_pts: torch.Tensor  # B, C, Z, Y, X
    vol_T_rig: torch.Tensor  # B, 4, 4
    rgb_term: torch.Tensor | None = None  # B, C_fused, Z, X: the fusion convolution's camera part, once computed


class CalibBEV(nn.Module):
    per_camera_chunk_bytes = 512 * 2**20  # memory for the LiDAR volumes of one per-camera chunk (see per_camera)

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        C = cfg.channels
        H, W = cfg.image_size
        if H % 16 or W % 16:
            raise BadInputError(f"image_size must be multiples of 16, got {cfg.image_size}")
        self.grid = VoxelGrid.from_config(cfg.volume)
        Y = self.grid.size[1]
        self.image_encoder = ImageEncoder(cfg.image.depth, cfg.image.width, cfg.image.c_rgb, C, cfg.image.norm)
        if cfg.image.pretrained:
            load_torchvision_resnet(self.image_encoder.backbone, cfg.image.pretrained)
        self.point_encoder = PointEncoder(cfg.points, C)
        self.fusion = Fusion((2 * C + int(cfg.volume.occupancy_channel)) * Y, cfg.bev.fusion_channels)
        dec = (cfg.bev.fusion_channels, cfg.bev.decoder_depth, cfg.bev.decoder_width, cfg.bev.head_hidden,
               cfg.bev.translation_scale, cfg.bev.decoder_norm)
        self.implicit = AlignmentDecoder(*dec)
        self.explicit = AlignmentDecoder(*dec)
        # CLIP temperature γ, learned; S = exp(γ) F̃_rgb F̃_ptsᵀ.
        self.clip_logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / cfg.clip_temperature)))
        self.stage = "implicit"

    # -- stages and parameter groups -----------------------------------------------------------------------------------

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Named parameter groups; a training stage is a choice of groups (and their learning rates)."""
        return {
            "image_encoder": list(self.image_encoder.parameters()),
            "point_encoder": list(self.point_encoder.parameters()),
            "fusion": list(self.fusion.parameters()),
            "implicit": list(self.implicit.parameters()),
            "clip": [self.clip_logit_scale],
            "explicit": list(self.explicit.parameters()),
        }

    @staticmethod
    def trainable_groups(stage: str) -> tuple[str, ...]:
        if stage == "implicit":
            return ("image_encoder", "point_encoder", "fusion", "implicit", "clip")
        if stage == "explicit":
            return ("explicit",)
        raise BadInputError(f"unknown stage {stage!r}; expected one of {', '.join(STAGES)}")

    def set_stage(self, stage: str) -> CalibBEV:
        """Select the stage: sets ``requires_grad`` per group and keeps frozen modules in eval mode (BatchNorm)."""
        trainable = set(self.trainable_groups(stage))
        self.stage = stage
        for name, params in self.param_groups().items():
            for p in params:
                p.requires_grad_(name in trainable)
        return self.train(self.training)

    def _frozen_modules(self) -> list[nn.Module]:
        if self.stage == "explicit":
            return [self.image_encoder, self.point_encoder, self.fusion, self.implicit]
        return [self.explicit]

    def train(self, mode: bool = True) -> CalibBEV:
        super().train(mode)
        for m in self._frozen_modules():
            m.eval()
        return self

    def init_explicit_from_implicit(self) -> None:
        """Stage 2 starts from the stage-1 decoder and heads (the paper's initialisation)."""
        self.explicit.load_state_dict(self.implicit.state_dict())

    # -- forward -------------------------------------------------------------------------------------------------------

    def encode(self, batch: CalibBatch) -> tuple[_Encoded, dict[str, torch.Tensor]]:
        batch.check()
        B, NC, _, H, W = batch.images.shape
        if (H, W) != tuple(self.cfg.image_size):
            raise ShapeError(f"images are {H}x{W}, the model was configured for {self.cfg.image_size}")
        f_rgb, f_c = self.image_encoder(batch.images.flatten(0, 1))  # B·NC, C_rgb, h, w / B·NC, C, h, w
        f_rgb = f_rgb.unflatten(0, (B, NC))
        f_c = f_c.unflatten(0, (B, NC))
        with _fp32(batch.images):  # projections and voxel indices in float32 even under bf16 autocast
            cam_T_vol = se3_inverse(batch.rig_T_cam) @ se3_inverse(batch.vol_T_rig).unsqueeze(1)  # B, NC, 4, 4
            vol_rgb, valid = lift_images(f_c.float(), batch.K, cam_T_vol, (H, W), self.grid, batch.cam_mask,
                                         stride=self.image_encoder.stride)
            xyz_vol = transform_points(batch.vol_T_rig, batch.points[..., :3])  # B, P, 3
        pts_vol = torch.cat([xyz_vol, batch.points[..., 3:4]], dim=-1)
        f_pts, f_pts_c = self.point_encoder(pts_vol)  # B, P, C_pts / B, P, C
        with _fp32(batch.images):
            vol_pts, occupancy = scatter_points(f_pts_c.float(), xyz_vol, self.grid, batch.point_mask)
            if self.cfg.volume.occupancy_channel:
                vol_pts = torch.cat([vol_pts, torch.log1p(occupancy).unsqueeze(1)], dim=1)  # B, C+1, Z, Y, X
        enc = _Encoded(volume_to_bev(vol_rgb), vol_pts, batch.vol_T_rig)
        extras = {"f_rgb": f_rgb, "f_pts": f_pts, "coverage": valid.flatten(2).mean(-1), "occupancy": occupancy,
                  "xyz_vol": xyz_vol, "f_cam": f_c}
        return enc, extras

    def explicit_step(self, enc: _Encoded, delta_vol: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Warp the LiDAR volume by ``delta_vol (B, 4, 4)``, fuse, run the second decoder: ``(Δ_fine, t, sincos)``.

        Also the unit of test-time refinement: call again with ``Δ_fine @ delta_vol`` to iterate.
        """
        with _fp32(enc.vol_pts):
            warped = warp_volume(enc.vol_pts.float(), delta_vol.float(), self.grid)
        if enc.rgb_term is None:
            enc.rgb_term = self.fusion.rgb_term(enc.bev_rgb)
        t, sc = self.explicit(self.fusion.combine(enc.rgb_term, self.fusion.pts_term(volume_to_bev(warped))))
        with _fp32(t):
            t, sc = t.float(), sc.float()
            return pose_from_head(t, sc), t, sc

    def forward(self, batch: CalibBatch, run_explicit: bool | None = None) -> CalibOutput:
        """``run_explicit`` defaults to True in the explicit stage and False in the implicit one."""
        explicit = self.stage == "explicit" if run_explicit is None else run_explicit
        frozen_front = self.stage == "explicit"
        with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen_front):
            enc, extras = self.encode(batch)
            enc.rgb_term = self.fusion.rgb_term(enc.bev_rgb)
            pts_term = self.fusion.pts_term(volume_to_bev(enc.vol_pts))
            t_c, sc_c = self.implicit(self.fusion.combine(enc.rgb_term, pts_term))
            with _fp32(t_c):
                t_c, sc_c = t_c.float(), sc_c.float()
                delta_coarse = pose_from_head(t_c, sc_c)
        B = delta_coarse.shape[0]
        eye = torch.eye(4, dtype=delta_coarse.dtype, device=delta_coarse.device).expand(B, 4, 4)
        t_f = sc_f = None
        delta_fine = eye
        if explicit:
            delta_fine, t_f, sc_f = self.explicit_step(enc, delta_coarse.detach())
        delta = delta_fine @ delta_coarse
        delta_rig = se3_inverse(batch.vol_T_rig) @ delta @ batch.vol_T_rig
        extras["encoded_bev_rgb"] = enc.bev_rgb
        extras["fusion_rgb_term"] = enc.rgb_term
        return CalibOutput(
            delta_coarse=delta_coarse, delta_fine=delta_fine, delta=delta, delta_rig=delta_rig, t_coarse=t_c,
            sc_coarse=sc_c, t_fine=t_f, sc_fine=sc_f, coverage=extras.pop("coverage"), f_rgb=extras.pop("f_rgb"),
            f_pts=extras.pop("f_pts"), extras={**extras, "vol_pts": enc.vol_pts},
        )

    @torch.no_grad()
    def refine(self, batch: CalibBatch, iterations: int, tol_deg: float = 0.01, tol_m: float = 0.001,
               out: CalibOutput | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Test-time iterative explicit refinement: Δ ← Δ_fine(Δ) @ Δ, starting from the coarse estimate, until the
        update is below ``tol_deg`` / ``tol_m`` for every frame or ``iterations`` explicit steps have run
        (``iterations = 1`` is the plain two-stage network). Pass ``out`` (a forward pass of the same batch) to reuse
        its encodings. Returns the final ``Δ_vol (B, 4, 4)`` and the estimate after each step (index 0 = coarse)."""
        if out is None:
            out = self.forward(batch, run_explicit=False)
        enc = _Encoded(out.extras["encoded_bev_rgb"], out.extras["vol_pts"], batch.vol_T_rig,
                       out.extras.get("fusion_rgb_term"))
        return self._refine_from(enc, out.delta_coarse, iterations, tol_deg, tol_m)

    def _refine_from(self, enc: _Encoded, delta: torch.Tensor, iterations: int, tol_deg: float, tol_m: float
                     ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        from calibbev.geometry import rotation_geodesic_deg

        history = [delta]
        for _ in range(iterations):
            d_fine, _, _ = self.explicit_step(enc, delta)
            delta = d_fine @ delta
            history.append(delta)
            eye = torch.eye(4, dtype=delta.dtype, device=delta.device).expand_as(d_fine)
            rot = rotation_geodesic_deg(d_fine, eye)
            trans = d_fine[:, :3, 3].norm(dim=-1)
            if bool((rot < tol_deg).all() and (trans < tol_m).all()):
                break
        return delta, history

    @torch.no_grad()
    def per_camera(self, batch: CalibBatch, out: CalibOutput, iterations: int = 1, rows: list[int] | None = None,
                   tol_deg: float = 0.01, tol_m: float = 0.001) -> torch.Tensor:
        """Each camera alone: ``Δ_vol (R, NC, 4, 4)`` for the batch ``rows`` (default all), from the fused pass ``out``
        of the same batch. ``iterations = 0`` stops at the coarse stage; otherwise as :meth:`refine`.

        The same as running the network on a copy of each frame holding only that camera
        (:func:`calibbev.model.inputs.select_cameras`), without running the encoders again: image features are per
        image, the point features do not depend on the cameras, and the volume placement is the fused one; only the
        lifting (the masked mean over one camera), the fusion and the decoders run per camera. Padding camera slots
        (``cam_mask`` False) get the identity.
        """
        r = list(range(batch.images.shape[0])) if rows is None else list(rows)
        f_cam = out.extras["f_cam"][r]  # R, NC, C, h, w
        vol_pts = out.extras["vol_pts"][r]
        K, rig_T_cam, cam_mask, vol_T_rig = batch.K[r], batch.rig_T_cam[r], batch.cam_mask[r], batch.vol_T_rig[r]
        H, W = batch.images.shape[-2:]
        R, NC = cam_mask.shape
        # the LiDAR term of the coarse fusion is the same for every camera of a frame: once per frame
        pts_term = self.fusion.pts_term(volume_to_bev(vol_pts))
        bevs, slots = [], []  # every (frame, camera) pair in one batch, for the fusion and the decoders
        for c in range(NC):
            have = cam_mask[:, c].nonzero().flatten()
            if have.numel() == 0:
                continue
            with _fp32(f_cam):
                cam_T_vol = se3_inverse(rig_T_cam[have, c:c + 1]) @ se3_inverse(vol_T_rig[have]).unsqueeze(1)
                vol_rgb, _ = lift_images(f_cam[have, c:c + 1].float(), K[have, c:c + 1], cam_T_vol, (H, W), self.grid,
                                         cam_mask[have, c:c + 1], stride=self.image_encoder.stride)
            bevs.append(volume_to_bev(vol_rgb))
            slots += [(int(i), c) for i in have]
        result = torch.eye(4, dtype=torch.float32, device=f_cam.device).repeat(R, NC, 1, 1)
        if not slots:
            return result
        bev_rgb = torch.cat(bevs)
        # Each slot holds a copy of its frame's LiDAR volume (and a warped one): chunk the slots so that this stays
        # near 512 MB whatever the preset's volume size.
        per_slot = 3 * vol_pts[0].numel() * vol_pts.element_size()
        chunk = max(1, int(self.per_camera_chunk_bytes // per_slot))
        for s0 in range(0, len(slots), chunk):
            part = slots[s0:s0 + chunk]
            frame_of = torch.tensor([i for i, _ in part], device=f_cam.device)
            enc = _Encoded(bev_rgb[s0:s0 + len(part)], vol_pts[frame_of], vol_T_rig[frame_of])
            enc.rgb_term = self.fusion.rgb_term(enc.bev_rgb)
            t_c, sc_c = self.implicit(self.fusion.combine(enc.rgb_term, pts_term[frame_of]))
            with _fp32(t_c):
                delta = pose_from_head(t_c.float(), sc_c.float())
            if iterations > 0:
                delta, _ = self._refine_from(enc, delta, iterations, tol_deg, tol_m)
            for k, (i, c) in enumerate(part):
                result[i, c] = delta[k].float()
        return result


def parameter_counts(model: CalibBEV) -> dict[str, int]:
    return {name: sum(p.numel() for p in params) for name, params in model.param_groups().items()}
