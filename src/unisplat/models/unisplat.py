"""The UniSplat network (paper §3; DESIGN §5): dual masking, coarse/final camera heads, coarse-to-fine
Gaussians, DPT point head — images in, :class:`~unisplat.types.ModelOutput` out.

Nothing but images enters ``forward``: no ground-truth camera reaches the network. The importance map J
(eq. 5) is rendered from G_geo at the decoded C_coarse; S, RGB and expected depth are rendered from
G_sem / G_app at the decoded C_final, so gradients reach both camera heads through the cameras. J carries
gradient only into β (the importance scores), so L_imp cannot move the coarse geometry.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn

from unisplat.geometry.camera import decode_pose
from unisplat.models.attention import patch_grid_hw
from unisplat.models.decoder import DecoderOutput, MultiViewDecoder
from unisplat.models.heads.camera import CameraHead
from unisplat.models.heads.gaussians import AnchorGaussianHead, ChildGaussianHead, CoarseGaussianHead
from unisplat.models.heads.point import DPTPointHead
from unisplat.models.masking import (
    DECODER_MASKS,
    ENCODER_MASKS,
    DecoderMaskKind,
    EncoderMaskKind,
    encoder_mask,
    geometry_aware_mask,
    mask_generator,
    patch_importance,
)
from unisplat.models.heads.view_flow import ViewFlowTokens
from unisplat.registry import ENCODERS
from unisplat.render import SplatRenderer
from unisplat.safeload import load_torch_file
from unisplat.types import Cameras, Gaussians, ModelOutput, RenderOutput

VIEW_CHANNELS = ("rgb", "depth", "sem", "sem_expanded")


def decode_cameras(enc: Float[Tensor, "b v 9"], image_hw: tuple[int, int]) -> Cameras:
    """Decode a 9-d pose encoding to ``Cameras`` at ``image_hw`` (in fp32, outside autocast)."""
    with torch.autocast(enc.device.type, enabled=False):
        viewmats, Ks = decode_pose(enc.float(), image_hw)
    return Cameras(viewmats, Ks, image_hw)


class UniSplat(nn.Module):
    """UniSplat: multi-view ViT encoder + multi-head decoder with Gaussian, camera and point heads.

    Args:
        encoder: registered encoder name (``vit_tiny_test``, ``vit_small``, ``vit_base``, ``vit_large``).
        image_size: (H, W) of the input views.
        patch_size: patch side; None keeps the encoder's (16; 8 for ``vit_tiny_test``).
        encoder_width: encoder token width; None keeps the registered size's.
        encoder_depth: encoder blocks (alternating frame/global); None keeps the registered size's.
        encoder_heads: encoder attention heads; None keeps the registered size's.
        num_registers: register tokens per view.
        gaussian_grid: (g_h, g_w) grid of Gaussian latent tokens per view, N_g = g_h·g_w (Table A4).
        decoder_width: decoder width.
        decoder_depth: decoder blocks (alternating frame/global).
        decoder_heads: decoder attention heads.
        camera_iterations: refinement iterations of both camera heads.
        camera_trunk_depth: attention blocks per iteration in each camera head.
        sem_children: K_s, semantic Gaussians per anchor.
        app_children: K_a, appearance Gaussians per semantic Gaussian.
        enc_mask: encoder mask type ``random`` | ``croco`` | ``none`` (Table 8).
        enc_mask_ratio: ρ_e (for ``croco`` the ratio of views ≥ 1; CroCo uses 0.9).
        dec_mask: decoder mask type ``geometry`` (top-ρ_d patches of J) | ``none`` (Table 8).
        dec_mask_ratio: ρ_d, the fraction of each view's encoder-visible patches the decoder loses.
        coarse_to_fine: anchor → semantic → appearance Gaussians; False renders G_anchor for everything (Table 5).
        local_gaussian_skip: add to each decoder Gaussian token the mean decoder patch token of its grid cell
            before the anchor head (the tokens are tied to the pixel grid, DESIGN §5.2; speeds up learning).
        camera_flow: add cross-view flow tokens (where each view's patches are found in view 0,
            :mod:`~unisplat.models.heads.view_flow`) to the camera tokens of both camera heads; an aid for short runs
            (the tiny CPU config), off in the paper configuration.
        camera_flow_temperature: softmax temperature of the flow tokens' patch matching.
        sem_dim: width of the rendered semantic field S (γ).
        teacher_sem_dim: width the 1×1 conv expands S to (the teacher's feature dimension).
        init_depth: depth of every G_geo centre and of the point head's prior at init (the scene scale the
            teacher's points live in).
        point_features: width of the DPT fusion path.
        grad_checkpointing: activation checkpointing in encoder and decoder blocks.
        pretrained_encoder: local ViT checkpoint (timm/MAE naming) loaded into the encoder.
    """

    def __init__(
        self,
        encoder: str = "vit_large",
        image_size: tuple[int, int] = (256, 256),
        patch_size: int | None = None,
        encoder_width: int | None = None,
        encoder_depth: int | None = None,
        encoder_heads: int | None = None,
        num_registers: int = 4,
        gaussian_grid: tuple[int, int] = (16, 16),
        decoder_width: int = 512,
        decoder_depth: int = 8,
        decoder_heads: int = 8,
        camera_iterations: int = 4,
        camera_trunk_depth: int = 4,
        sem_children: int = 10,
        app_children: int = 10,
        enc_mask: EncoderMaskKind = "random",
        enc_mask_ratio: float = 0.5,
        dec_mask: DecoderMaskKind = "geometry",
        dec_mask_ratio: float = 0.5,
        coarse_to_fine: bool = True,
        local_gaussian_skip: bool = True,
        camera_flow: bool = False,
        camera_flow_temperature: float = 0.02,
        sem_dim: int = 64,
        teacher_sem_dim: int = 512,
        init_depth: float = 2.5,
        point_features: int = 256,
        grad_checkpointing: bool = False,
        pretrained_encoder: str | None = None,
    ) -> None:
        super().__init__()
        self.config = _plain({k: v for k, v in locals().items() if k not in ("self", "__class__")})
        if enc_mask not in ENCODER_MASKS:
            raise ValueError(f"UniSplat: enc_mask must be one of {ENCODER_MASKS}, got {enc_mask!r}")
        if dec_mask not in DECODER_MASKS:
            raise ValueError(f"UniSplat: dec_mask must be one of {DECODER_MASKS}, got {dec_mask!r}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.gaussian_grid = (int(gaussian_grid[0]), int(gaussian_grid[1]))
        self.enc_mask, self.enc_mask_ratio = enc_mask, float(enc_mask_ratio)
        self.dec_mask, self.dec_mask_ratio = dec_mask, float(dec_mask_ratio)
        self.coarse_to_fine, self.local_gaussian_skip = coarse_to_fine, local_gaussian_skip
        overrides = dict(embed_dim=encoder_width, depth=encoder_depth, num_heads=encoder_heads, patch_size=patch_size)
        self.encoder = ENCODERS.build(
            encoder,
            **{k: v for k, v in overrides.items() if v is not None},
            image_size=self.image_size,
            gaussian_grid=self.gaussian_grid,
            num_registers=num_registers,
            grad_checkpointing=grad_checkpointing,
            pretrained=pretrained_encoder,
        )
        self.patch_size = self.encoder.patch_size
        self.grid_hw = patch_grid_hw(self.image_size, self.patch_size, "UniSplat")
        self.decoder = MultiViewDecoder(
            self.encoder.embed_dim, decoder_width, decoder_depth, decoder_heads, grad_checkpointing=grad_checkpointing
        )
        self._build_heads(camera_trunk_depth, camera_iterations, sem_children, app_children, sem_dim, init_depth)
        channels = [point_features * m for m in (1, 2, 4, 4)][: len(self.decoder.out_layers)]
        self.point_head = DPTPointHead(decoder_width, point_features, channels, prior_depth=init_depth)
        self.sem_expand = nn.Conv2d(sem_dim, teacher_sem_dim, 1)
        self.renderer = SplatRenderer()
        self.camera_flow = camera_flow
        if camera_flow:
            dims = (self.encoder.embed_dim, self.decoder.embed_dim)
            self.view_flow = ViewFlowTokens(self.image_size, dims, temperature=camera_flow_temperature)

    def _build_heads(
        self, trunk_depth: int, iterations: int, sem_children: int, app_children: int, sem_dim: int, init_depth: float
    ) -> None:
        """Camera heads on encoder/decoder camera tokens and the Gaussian heads (children only with coarse-to-fine)."""
        d_enc, d_dec = self.encoder.embed_dim, self.decoder.embed_dim
        self.camera_coarse = CameraHead(d_enc, trunk_depth, _heads(d_enc), iterations)
        self.gaussian_coarse = CoarseGaussianHead(d_enc, self.gaussian_grid, init_depth=init_depth)
        self.camera_final = CameraHead(d_dec, trunk_depth, _heads(d_dec), iterations)
        self.gaussian_anchor = AnchorGaussianHead(d_dec, sem_dim=sem_dim)
        if self.coarse_to_fine:
            self.gaussian_sem = ChildGaussianHead(d_dec, sem_children, sem_dim=sem_dim)
            self.gaussian_app = ChildGaussianHead(d_dec, app_children, sem_dim=sem_dim)

    def masks(self, b: int, v: int, device: torch.device, mask_seed: int | None) -> Bool[Tensor, "b v p"]:
        """The encoder mask of this step (all False in eval mode)."""
        p = self.grid_hw[0] * self.grid_hw[1]
        kind = self.enc_mask if self.training else "none"
        return encoder_mask(kind, b, v, p, self.enc_mask_ratio, mask_generator(mask_seed)).to(device)

    def decoder_mask(
        self, importance: Float[Tensor, "b v 1 h w"], enc_mask: Bool[Tensor, "b v p"]
    ) -> Bool[Tensor, "b v p"]:
        """The geometry-aware decoder mask from the detached importance map (all False in eval or for ``none``)."""
        if not self.training or self.dec_mask == "none":
            return torch.zeros_like(enc_mask)
        scores = patch_importance(importance.detach(), self.patch_size)
        return geometry_aware_mask(scores, enc_mask, self.dec_mask_ratio)

    def forward(self, images: Float[Tensor, "b v 3 h w"], mask_seed: int | None = None) -> ModelOutput:
        """One UniSplat pass over the (context) views; ``mask_seed`` makes the training masks reproducible."""
        if images.ndim != 5 or images.shape[2] != 3 or tuple(images.shape[-2:]) != self.image_size:
            raise ValueError(
                f"UniSplat: images must be [b, v, 3, {self.image_size[0]}, {self.image_size[1]}], "
                f"got {tuple(images.shape)}"
            )
        b, v = images.shape[:2]
        hw = self.image_size
        enc_mask = self.masks(b, v, images.device, mask_seed)
        enc = self.encoder(images, enc_mask)
        flow = self.view_flow(images) if self.camera_flow else (0.0, 0.0)
        cams_coarse = self.camera_coarse(enc.camera + flow[0])
        cam_c = decode_cameras(cams_coarse[-1], hw)
        g_geo, _ = self.gaussian_coarse(enc.gaussian, cam_c.viewmats, cam_c.Ks, hw)
        importance = self.importance_map(g_geo, cam_c)
        dec_mask = self.decoder_mask(importance, enc_mask)
        dec = self.decoder(enc, enc_mask | dec_mask)
        cams_final = self.camera_final(dec.camera + flow[1])
        cam_f = decode_cameras(cams_final[-1], hw)
        g_anchor, anchor_latent = self.gaussian_anchor(self.local_gaussian_tokens(dec), g_geo)
        g_sem, g_app = self.fine_gaussians(g_anchor, anchor_latent)
        views = self.render_sets(g_sem, g_app, cam_f, VIEW_CHANNELS)
        points, conf = self.point_head(dec.layers, dec.grid_hw, hw)
        return ModelOutput(
            pose_enc_coarse=cams_coarse,
            pose_enc_final=cams_final,
            cameras_coarse=cam_c,
            cameras_final=cam_f,
            g_geo=g_geo,
            importance=importance,
            enc_mask=enc_mask,
            dec_mask=dec_mask,
            g_anchor=g_anchor,
            g_sem=g_sem,
            g_app=g_app,
            render_rgb=views.features["rgb"],
            render_depth=views.depth,
            render_alpha=views.alpha,
            render_sem=views.features["sem"],
            sem_expanded=views.features["sem_expanded"],
            points=points,
            points_conf=conf,
            tokens=enc.tokens,
            cls=enc.pooled(),
        )

    def local_gaussian_tokens(self, dec: DecoderOutput) -> Float[Tensor, "b v g c"]:
        """The decoder's Gaussian tokens, plus (``local_gaussian_skip``) the mean decoder patch token over each
        token's grid cell, so every anchor starts from what the decoder sees at its own pixels."""
        if not self.local_gaussian_skip:
            return dec.gaussian
        b, v, p, c = dec.patches.shape
        grid = dec.patches.reshape(b * v, *dec.grid_hw, c).permute(0, 3, 1, 2)
        local = F.adaptive_avg_pool2d(grid, self.gaussian_grid).flatten(2).transpose(1, 2)
        return dec.gaussian + local.reshape(b, v, -1, c)

    def importance_map(self, g_geo: Gaussians, cameras: Cameras) -> Float[Tensor, "b v 1 h w"]:
        """J (eq. 5) of G_geo at ``cameras``. Only β carries gradient: L_imp trains the importance scores, not
        the coarse geometry (whose blending weights σ_i·T_i are used as they are)."""
        carrier = dataclasses.replace(
            g_geo,
            means=g_geo.means.detach(),
            quats=g_geo.quats.detach(),
            scales=g_geo.scales.detach(),
            opacities=g_geo.opacities.detach(),
            features={"importance": g_geo.features["importance"]},
        )
        frozen = Cameras(cameras.viewmats.detach(), cameras.Ks.detach(), cameras.hw)
        return self.renderer(carrier, frozen, channels=("importance",), mode="RGB").features["importance"]

    def fine_gaussians(self, g_anchor: Gaussians, anchor_latent: Tensor) -> tuple[Gaussians, Gaussians]:
        """G_sem and G_app (eq. 7–8); without coarse-to-fine both are G_anchor."""
        if not self.coarse_to_fine:
            return g_anchor, g_anchor
        g_sem, sem_latent = self.gaussian_sem(g_anchor, anchor_latent)
        g_app, _ = self.gaussian_app(g_sem, sem_latent)
        return g_sem, g_app

    def render_views(
        self, output: ModelOutput, cameras: Cameras, channels: tuple[str, ...] = ("rgb", "depth")
    ) -> RenderOutput:
        """Render ``output``'s scene at other ``cameras`` (e.g. target views): ``rgb`` / ``depth`` (expected
        depth) from G_app, ``sem`` (S) from G_sem and ``sem_expanded`` (S at H/2 at the teacher's width, as
        the OVSS protocol reads it). Returns the features by name, the depth (None unless asked) and the
        alpha of the first set rendered (G_app's when rgb or depth is asked)."""
        return self.render_sets(output.g_sem, output.g_app, cameras, channels)

    def render_sets(
        self, g_sem: Gaussians, g_app: Gaussians, cameras: Cameras, channels: tuple[str, ...]
    ) -> RenderOutput:
        """The named channels of :meth:`render_views` from G_sem / G_app (one pass when they are one set)."""
        unknown = [c for c in channels if c not in VIEW_CHANNELS]
        if isinstance(channels, str) or not channels or unknown:
            raise ValueError(f"UniSplat.render_views: channels must be a non-empty subset of {VIEW_CHANNELS}, got {channels!r}")
        want_depth = "depth" in channels
        want_rgb = "rgb" in channels
        want_sem = "sem" in channels or "sem_expanded" in channels
        sets: list[tuple[Gaussians, tuple[str, ...], bool]] = []
        if not self.coarse_to_fine and want_sem:  # one set (G_anchor): one pass
            sets.append((g_app, ("rgb", "sem") if want_rgb else ("sem",), want_depth))
        else:
            if want_rgb or want_depth:
                sets.append((g_app, ("rgb",) if want_rgb else (), want_depth))
            if want_sem:
                sets.append((g_sem, ("sem",), False))
        features: dict[str, Tensor] = {}
        depth = alpha = None
        for gaussians, names, with_depth in sets:
            mode = ("RGB+ED" if with_depth else "RGB") if names else "ED"
            out = self.renderer(gaussians, cameras, channels=names or ("rgb",), mode=mode)
            features.update(out.features)
            depth = out.depth if with_depth else depth
            alpha = out.alpha if alpha is None else alpha
        if "sem_expanded" in channels:
            features["sem_expanded"] = self.expand_semantics(features["sem"])
        return RenderOutput(features={c: features[c] for c in channels if c in features}, depth=depth, alpha=alpha)

    def expand_semantics(self, sem: Float[Tensor, "b v c h w"]) -> Float[Tensor, "b v d h2 w2"]:
        """Area-downsample S to H/2 and expand it to the teacher's width with the 1×1 conv (as LSM)."""
        b, v, c, h, w = sem.shape
        x = F.adaptive_avg_pool2d(sem.reshape(b * v, c, h, w), (h // 2, w // 2))
        x = self.sem_expand(x.to(self.sem_expand.weight.dtype)).float()
        return x.reshape(b, v, -1, h // 2, w // 2)


def _heads(dim: int) -> int:
    """Attention heads for a camera-head trunk: 64-wide heads where possible, else the largest divisor ≤ 8."""
    if dim % 64 == 0:
        return dim // 64
    return next(h for h in range(8, 0, -1) if dim % h == 0)


def _plain(obj: Any) -> Any:
    """Tuples to lists so the configuration is plain YAML/JSON."""
    if isinstance(obj, (tuple, list)):
        return [_plain(o) for o in obj]
    if isinstance(obj, dict):
        return {k: _plain(o) for k, o in obj.items()}
    return obj


def load_unisplat(
    checkpoint: str,
    map_location: str | torch.device = "cpu",
    *,
    trust: bool = False,
    trust_hint: str = "pass trust=True to load_unisplat",
) -> UniSplat:
    """Rebuild a :class:`UniSplat` from a Lightning checkpoint of :class:`~unisplat.tasks.PretrainTask`.

    The checkpoint's hyper-parameters hold ``model_config`` (the network's constructor arguments); the
    weights are those under ``model.`` in its state dict. The file is read without running code from it
    (:func:`unisplat.safeload.load_torch_file`); ``trust=True`` (the user's explicit word, named by
    ``trust_hint`` in the refusal) allows full unpickling of a checkpoint that needs it.
    """
    if not os.path.isfile(checkpoint):
        raise FileNotFoundError(f"load_unisplat: no checkpoint file at {checkpoint!r}")
    ckpt = load_torch_file(checkpoint, map_location, trust=trust, trust_hint=trust_hint)
    config = ckpt.get("hyper_parameters", {}).get("model_config")
    if config is None:
        raise KeyError(
            f"load_unisplat: {checkpoint!r} has no hyper_parameters['model_config'] (not a PretrainTask checkpoint?)"
        )
    model = UniSplat(**{**config, "pretrained_encoder": None})
    state = {k.removeprefix("model."): t for k, t in ckpt["state_dict"].items() if k.startswith("model.")}
    model.load_state_dict(state)
    return model


__all__ = ["VIEW_CHANNELS", "UniSplat", "decode_cameras", "load_unisplat"]
