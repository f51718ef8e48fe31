"""The UniSplat network (paper §3; DESIGN §5): dual masking, coarse/final camera heads, coarse-to-fine
Gaussians, DPT point head — images in, :class:`~unisplat.types.ModelOutput` out.

Nothing but images enters ``forward``: no ground-truth camera reaches the network. The importance map J
(eq. 5) is rendered from G_geo at the decoded C_coarse; S, RGB and expected depth are rendered from
G_sem / G_app at the decoded C_final, so gradients reach both camera heads through the cameras. J carries
gradient only into β (the importance scores), so L_imp cannot move the coarse geometry.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from typing import Any, Callable

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn

from unisplat.composition import build_value, class_path, is_tree, part_factory, part_tree, plain, resolve_class
from unisplat.geometry.camera import decode_pose
from unisplat.models.attention import Block, patch_grid_hw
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
from unisplat.models.encoder import MultiViewEncoder
from unisplat.models.heads.view_flow import ViewFlowTokens
from unisplat.models.image_colour import BACKGROUNDS, context_mean_background, image_shortcut
from unisplat.registry import DECODERS, ENCODERS, HEADS, RENDERERS, Registry
from unisplat.render import SplatRenderer
from unisplat.safeload import load_torch_file
from unisplat.types import Cameras, Gaussians, ModelOutput, RenderOutput

VIEW_CHANNELS = ("rgb", "depth", "sem", "sem_expanded")
# the injected parts (factories the model calls with what they must agree on) and the renderer object
PART_NAMES = ("encoder", "decoder", "camera_coarse", "camera_final", "gaussian_coarse", "gaussian_anchor",
              "gaussian_sem", "gaussian_app", "point_head", "view_flow")  # fmt: skip


def decode_cameras(enc: Float[Tensor, "b v 9"], image_hw: tuple[int, int]) -> Cameras:
    """Decode a 9-d pose encoding to ``Cameras`` at ``image_hw`` (in fp32, outside autocast)."""
    with torch.autocast(enc.device.type, enabled=False):
        viewmats, Ks = decode_pose(enc.float(), image_hw)
    return Cameras(viewmats, Ks, image_hw)


class UniSplat(nn.Module):
    """UniSplat: multi-view ViT encoder + multi-head decoder with Gaussian, camera and point heads (paper §3).

    Every part is injected: a registry name (``vit_small``, ``camera``, ``torch`` …) or a ``class_path`` with
    its own ``init_args``. The model supplies what parts must agree on — the image size to the encoder, each
    head's input width, the encoder's Gaussian grid and ``init_depth`` to the coarse Gaussian head, the anchor
    head's ``sem_dim`` to the child heads — so each knob lives once. :attr:`config` is the class-path tree of
    the built model; :meth:`from_config` rebuilds it (checkpoints, :func:`load_unisplat`).

    Args:
        image_size: (H, W) of the input views (the encoder's positional grid, the flow tokens).
        encoder: the multi-view ViT, ``(image_size) -> MultiViewEncoder`` (``ENCODERS`` name or class_path).
        decoder: ``(encoder width) -> MultiViewDecoder`` (``DECODERS`` name or class_path).
        camera_coarse: ``(encoder width) -> CameraHead`` on the encoder's camera tokens (C_coarse).
        camera_final: ``(decoder width) -> CameraHead`` on the decoder's camera tokens (C_final); None = the
            same factory as ``camera_coarse``.
        gaussian_coarse: ``(encoder width, Gaussian grid, init_depth) -> CoarseGaussianHead`` (G_geo).
        gaussian_anchor: ``(decoder width) -> AnchorGaussianHead`` (G_anchor; its ``sem_dim`` is γ's width).
        gaussian_sem: ``(decoder width, sem_dim) -> ChildGaussianHead`` (G_sem, K_s = its ``children``).
        gaussian_app: ``(decoder width, sem_dim) -> ChildGaussianHead`` (G_app, K_a = its ``children``).
        point_head: ``(decoder width, decoder layers, init_depth) -> DPTPointHead``.
        renderer: the Gaussian renderer (``RENDERERS`` name or a ``SplatRenderer`` with its RasterSettings).
        view_flow: ``(image_size, (encoder width, decoder width)) -> ViewFlowTokens`` added to the camera
            tokens of both camera heads (an aid for short runs, the tiny CPU config); None = off (the paper).
        enc_mask: encoder mask type ``random`` | ``croco`` | ``none`` (Table 8).
        enc_mask_ratio: ρ_e (for ``croco`` the ratio of views ≥ 1; CroCo uses 0.9).
        dec_mask: decoder mask type ``geometry`` (top-ρ_d patches of J) | ``none`` (Table 8).
        dec_mask_ratio: ρ_d, the fraction of each view's encoder-visible patches the decoder loses.
        coarse_to_fine: anchor → semantic → appearance Gaussians; False renders G_anchor for everything (Table 5)
            and builds no child heads.
        local_gaussian_skip: add to each decoder Gaussian token the mean decoder patch token of its grid cell
            before the anchor head (the tokens are tied to the pixel grid, DESIGN §5.2; speeds up learning).
        teacher_sem_dim: width the 1×1 conv expands S to (the teacher's feature dimension).
        init_depth: depth of every G_geo centre and of the point head's prior at init (the scene scale the
            teacher's points live in).
        rgb_shortcut: G_app colours start from the input image — rgb = σ(logit(I_src(π(μ))) + θ), the colour where
            each appearance Gaussian's centre projects in its own view at C_final, θ the head's colour logit
            (:func:`~unisplat.models.image_colour.image_shortcut`; the image input of pixelSplat/MVSplat/NoPoSplat's
            Gaussian heads). False = the paper's θ alone.
        background: colour behind the Gaussians in every RGB render: ``black`` (0) or ``context_mean`` (the mean
            colour of the scene's input views), also behind target-view renders (:meth:`render_views`).
        train_background: the background of training-mode passes instead: ``black``, ``random`` (a uniformly random
            colour per scene, drawn with the mask seed when one is given) or None (= ``background``). Behind the
            training renders ``context_mean`` is a colour the Gaussians can blend with: the tiny model turned them
            transparent (context α 0.36 after 300 steps); ``black`` or ``random`` make the photometric loss accept
            only Gaussians that cover the views, and ``context_mean`` then fills what a new view sees uncovered.
        compile_blocks: compile every transformer block (encoder, decoder) with ``torch.compile`` (inductor,
            on first use; weights and state-dict keys unchanged). Off by default, since it does not pay on CPU:
            ``tools/bench/bench_compile.py`` on the tiny config (batch 4×2×64², 2-core CPU, 1 thread, load
            2.2–3.0, torch 2.14.1), three runs: the first training step takes 48 s with a cold inductor cache
            (~26 s of it waiting on the C++ compile, ~16 s code generation; eager 1.1 s) and 4.5 s with a warm
            one, the first eval forward 7–9 s (warm 2.2 s); after that the training step is 0.98–1.04× as fast
            as eager and the eval forward 1.01–1.07× (the blocks are a small part of a step dominated by the
            renderer), so a 300-step tiny run is 0.82–0.86× as fast cold and 0.99× warm. Not measured on a GPU.
    """

    #: The text encoder matching the semantics it was trained on (:mod:`unisplat.text.record`), set by
    #: :class:`~unisplat.tasks.PretrainTask` from the shards and by :func:`load_unisplat` from a checkpoint.
    text_encoder_record: dict | None = None

    def __init__(
        self,
        image_size: tuple[int, int] = (256, 256),
        encoder: str | Callable[[tuple[int, int]], MultiViewEncoder] = "vit_large",
        decoder: str | Callable[[int], MultiViewDecoder] = "multiview",
        camera_coarse: str | Callable[[int], CameraHead] = "camera",
        camera_final: str | Callable[[int], CameraHead] | None = None,
        gaussian_coarse: str | Callable[[int, tuple[int, int], float], CoarseGaussianHead] = "gaussian_coarse",
        gaussian_anchor: str | Callable[[int], AnchorGaussianHead] = "gaussian_anchor",
        gaussian_sem: str | Callable[[int, int], ChildGaussianHead] = "gaussian_child",
        gaussian_app: str | Callable[[int, int], ChildGaussianHead] = "gaussian_child",
        point_head: str | Callable[[int, int, float], DPTPointHead] = "dpt_point",
        renderer: str | SplatRenderer = "torch",
        view_flow: str | Callable[[tuple[int, int], tuple[int, ...]], ViewFlowTokens] | None = None,
        enc_mask: EncoderMaskKind = "random",
        enc_mask_ratio: float = 0.5,
        dec_mask: DecoderMaskKind = "geometry",
        dec_mask_ratio: float = 0.5,
        coarse_to_fine: bool = True,
        local_gaussian_skip: bool = True,
        teacher_sem_dim: int = 512,
        init_depth: float = 2.5,
        rgb_shortcut: bool = False,
        background: str = "black",
        train_background: str | None = None,
        compile_blocks: bool = False,
    ) -> None:
        super().__init__()
        if enc_mask not in ENCODER_MASKS:
            raise ValueError(f"UniSplat: enc_mask must be one of {ENCODER_MASKS}, got {enc_mask!r}")
        if dec_mask not in DECODER_MASKS:
            raise ValueError(f"UniSplat: dec_mask must be one of {DECODER_MASKS}, got {dec_mask!r}")
        if background not in BACKGROUNDS:
            raise ValueError(f"UniSplat: background must be one of {BACKGROUNDS}, got {background!r}")
        if train_background not in (None, *BACKGROUNDS, "random"):
            raise ValueError(
                f"UniSplat: train_background must be None or one of {(*BACKGROUNDS, 'random')}, got {train_background!r}"
            )
        if init_depth <= 0:
            raise ValueError(f"UniSplat: init_depth must be > 0, got {init_depth}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.enc_mask, self.enc_mask_ratio = enc_mask, float(enc_mask_ratio)
        self.dec_mask, self.dec_mask_ratio = dec_mask, float(dec_mask_ratio)
        self.coarse_to_fine, self.local_gaussian_skip = bool(coarse_to_fine), bool(local_gaussian_skip)
        self.teacher_sem_dim, self.init_depth = int(teacher_sem_dim), float(init_depth)
        self.rgb_shortcut, self.background = bool(rgb_shortcut), background
        self.train_background = train_background
        self._supplied: dict[str, int] = {}
        self.encoder = self._part("encoder", ENCODERS, encoder, self.image_size)
        self.patch_size, self.gaussian_grid = self.encoder.patch_size, self.encoder.gaussian_grid
        self.grid_hw = patch_grid_hw(self.image_size, self.patch_size, "UniSplat")
        d_enc = self.encoder.embed_dim
        self.decoder = self._part("decoder", DECODERS, decoder, d_enc)
        d_dec = self.decoder.embed_dim
        self.camera_coarse = self._part("camera_coarse", HEADS, camera_coarse, d_enc)
        self.camera_final = self._part("camera_final", HEADS, camera_coarse if camera_final is None else camera_final, d_dec)
        self.gaussian_coarse = self._part("gaussian_coarse", HEADS, gaussian_coarse, d_enc, self.gaussian_grid, self.init_depth)
        self.gaussian_anchor = self._part("gaussian_anchor", HEADS, gaussian_anchor, d_dec)
        sem_dim = self.gaussian_anchor.sem_dim
        if self.coarse_to_fine:
            self.gaussian_sem = self._part("gaussian_sem", HEADS, gaussian_sem, d_dec, sem_dim)
            self.gaussian_app = self._part("gaussian_app", HEADS, gaussian_app, d_dec, sem_dim)
        self.point_head = self._part("point_head", HEADS, point_head, d_dec, len(self.decoder.out_layers), self.init_depth)
        self.sem_expand = nn.Conv2d(sem_dim, self.teacher_sem_dim, 1)
        self.renderer = RENDERERS.build(renderer) if isinstance(renderer, str) else renderer
        if not isinstance(self.renderer, SplatRenderer):
            raise TypeError(f"UniSplat: renderer must be a RENDERERS name or a SplatRenderer, got {type(renderer).__name__}")
        self.camera_flow = view_flow is not None
        if self.camera_flow:
            self.view_flow = self._part("view_flow", HEADS, view_flow, self.image_size, (d_enc, d_dec))
        self.compile_blocks = bool(compile_blocks)
        if self.compile_blocks:
            for module in self.modules():
                if isinstance(module, Block):
                    module.compile()

    def _part(self, name: str, registry: Registry, factory: Any, *supplied: Any) -> nn.Module:
        """Build part ``name`` from a registry name or a factory, giving it the ``supplied`` arguments."""
        build = registry.get(factory) if isinstance(factory, str) else factory
        if not callable(build):
            raise TypeError(f"UniSplat: {name} must be a {registry.name} name or a class_path factory, got {factory!r}")
        part = build(*supplied)
        if not isinstance(part, nn.Module):
            raise TypeError(f"UniSplat: {name} built a {type(part).__name__}, expected an nn.Module")
        self._supplied[name] = len(supplied)
        return part

    @property
    def config(self) -> dict[str, Any]:
        """The class-path tree of this model: rebuilds it with :meth:`from_config` (without the YAML)."""
        parts: dict[str, Any] = {}
        for name, count in self._supplied.items():
            part = getattr(self, name)
            supplied = list(inspect.signature(type(part).__init__).parameters)[1 : 1 + count]
            drop = {"pretrained": None} if "pretrained" in getattr(part, "init_args", {}) else None
            parts[name] = part_tree(part, supplied, drop)
        knobs = {
            "image_size": self.image_size, "enc_mask": self.enc_mask, "enc_mask_ratio": self.enc_mask_ratio,
            "dec_mask": self.dec_mask, "dec_mask_ratio": self.dec_mask_ratio, "coarse_to_fine": self.coarse_to_fine,
            "local_gaussian_skip": self.local_gaussian_skip, "teacher_sem_dim": self.teacher_sem_dim,
            "init_depth": self.init_depth, "rgb_shortcut": self.rgb_shortcut, "background": self.background,
            "train_background": self.train_background,
            "compile_blocks": self.compile_blocks, "view_flow": None,
        }  # fmt: skip
        args = {**plain(knobs), **parts, "renderer": part_tree(self.renderer)}
        return {"class_path": class_path(self), "init_args": args}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "UniSplat":
        """Rebuild a model from its :attr:`config` tree (parts by class_path inside the unisplat package)."""
        if not is_tree(config) or resolve_class(config["class_path"], "UniSplat.from_config") is not cls:
            raise ValueError(f"UniSplat.from_config: expected a tree with class_path {class_path(cls)}, got {str(config)[:200]}")
        args = dict(config.get("init_args") or {})
        factories = {k: part_factory(v, f"UniSplat.{k}") for k, v in args.items() if k in PART_NAMES}
        objects = {k: build_value(v, f"UniSplat.{k}") for k, v in args.items() if k not in PART_NAMES}
        return cls(**objects, **factories)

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
        cam_c = self.cameras_from(cams_coarse[-1])
        g_geo, _ = self.gaussian_coarse(enc.gaussian, cam_c.viewmats, cam_c.Ks, hw)
        importance = self.importance_map(g_geo, cam_c)
        dec_mask = self.decoder_mask(importance, enc_mask)
        dec = self.decoder(enc, enc_mask | dec_mask)
        cams_final = self.camera_final(dec.camera + flow[1])
        cam_f = self.cameras_from(cams_final[-1])
        g_anchor, anchor_latent = self.gaussian_anchor(self.local_gaussian_tokens(dec), g_geo)
        g_sem, g_app = self.fine_gaussians(g_anchor, anchor_latent)
        if self.rgb_shortcut:
            g_app = image_shortcut(g_app, images, cam_f)
        background = self.render_background(images, mask_seed)
        views = self.render_sets(g_sem, g_app, cam_f, VIEW_CHANNELS, background)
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
            rgb_background=background,
        )

    def cameras_from(self, pose_enc: Float[Tensor, "b v 9"]) -> Cameras:
        """C_coarse or C_final: a camera head's last pose encoding decoded at the input size. The one place the
        forward pass turns encodings into cameras, so a ceiling study can put other cameras there in a subclass
        (``tools/bench/camera_oracle.py`` puts the ground-truth ones)."""
        return decode_cameras(pose_enc, self.image_size)

    def render_background(self, images: Float[Tensor, "b v 3 h w"], mask_seed: int | None) -> Tensor | None:
        """The [b, 3] colour behind this pass's RGB renders (None = black): ``train_background`` in training mode
        when set, else ``background``."""
        kind = self.train_background if self.training and self.train_background is not None else self.background
        if kind == "random":
            colour = torch.rand(images.shape[0], 3, generator=mask_generator(None if mask_seed is None else mask_seed + 1))
            return colour.to(images.device)
        return context_mean_background(images) if kind == "context_mean" else None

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
        return self.render_sets(output.g_sem, output.g_app, cameras, channels, output.rgb_background)

    def render_sets(
        self, g_sem: Gaussians, g_app: Gaussians, cameras: Cameras, channels: tuple[str, ...],
        rgb_background: Float[Tensor, "b 3"] | None = None,
    ) -> RenderOutput:
        """The named channels of :meth:`render_views` from G_sem / G_app (one pass when they are one set), RGB
        over ``rgb_background`` (None = black)."""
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
            bg = {"rgb": rgb_background[:, None]} if rgb_background is not None and "rgb" in names else None
            out = self.renderer(gaussians, cameras, channels=names or ("rgb",), mode=mode, backgrounds=bg)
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


# Constructor arguments of the first build's UniSplat (30 flat knobs), which `migrate_first_build` maps.
FIRST_BUILD_KEYS = frozenset((
    "encoder", "image_size", "patch_size", "encoder_width", "encoder_depth", "encoder_heads", "num_registers",
    "gaussian_grid", "decoder_width", "decoder_depth", "decoder_heads", "camera_iterations", "camera_trunk_depth",
    "sem_children", "app_children", "enc_mask", "enc_mask_ratio", "dec_mask", "dec_mask_ratio", "coarse_to_fine",
    "local_gaussian_skip", "camera_flow", "camera_flow_temperature", "sem_dim", "teacher_sem_dim", "init_depth",
    "point_features", "grad_checkpointing", "pretrained_encoder",
))  # fmt: skip


def migrate_first_build(config: dict[str, Any]) -> dict[str, Any]:
    """The class-path tree of a first-build ``model_config`` (flat knobs): the same network, parameter for
    parameter (the state-dict keys did not change)."""
    from unisplat.models.encoder import ENCODER_SIZES

    unknown = sorted(set(config) - FIRST_BUILD_KEYS)
    if unknown:
        raise ValueError(f"migrate_first_build: keys {unknown} are not first-build UniSplat arguments")
    c = {**_first_build_defaults(), **config}
    if c["encoder"] not in ENCODER_SIZES:
        raise ValueError(f"migrate_first_build: encoder {c['encoder']!r} is not one of {sorted(ENCODER_SIZES)}")
    encoder = {k: v for k, v in ENCODER_SIZES[c["encoder"]].items()}
    for old, new in (("encoder_width", "embed_dim"), ("encoder_depth", "depth"), ("encoder_heads", "num_heads"),
                     ("patch_size", "patch_size")):  # fmt: skip
        if c[old] is not None:
            encoder[new] = c[old]
    encoder.update(gaussian_grid=c["gaussian_grid"], num_registers=c["num_registers"],
                   grad_checkpointing=c["grad_checkpointing"])  # fmt: skip
    tree = lambda path, **args: {"class_path": path, "init_args": plain(args)}  # noqa: E731
    camera = tree("unisplat.models.heads.camera.CameraHead", trunk_depth=c["camera_trunk_depth"],
                  iterations=c["camera_iterations"])  # fmt: skip
    args = {
        "image_size": plain(c["image_size"]),
        "encoder": tree("unisplat.models.encoder.MultiViewEncoder", **encoder),
        "decoder": tree("unisplat.models.decoder.MultiViewDecoder", embed_dim=c["decoder_width"],
                        depth=c["decoder_depth"], num_heads=c["decoder_heads"],
                        grad_checkpointing=c["grad_checkpointing"]),
        "camera_coarse": camera,
        "camera_final": None,  # the same head as camera_coarse
        "gaussian_anchor": tree("unisplat.models.heads.gaussians.AnchorGaussianHead", sem_dim=c["sem_dim"]),
        "gaussian_sem": tree("unisplat.models.heads.gaussians.ChildGaussianHead", children=c["sem_children"]),
        "gaussian_app": tree("unisplat.models.heads.gaussians.ChildGaussianHead", children=c["app_children"]),
        "point_head": tree("unisplat.models.heads.point.DPTPointHead", features=c["point_features"]),
        "view_flow": tree("unisplat.models.heads.view_flow.ViewFlowTokens", temperature=c["camera_flow_temperature"])
        if c["camera_flow"] else None,
        **{k: c[k] for k in ("enc_mask", "enc_mask_ratio", "dec_mask", "dec_mask_ratio", "coarse_to_fine",
                             "local_gaussian_skip", "teacher_sem_dim", "init_depth")},
    }  # fmt: skip
    return {"class_path": class_path(UniSplat), "init_args": args}


def _first_build_defaults() -> dict[str, Any]:
    return dict(
        encoder="vit_large", image_size=(256, 256), patch_size=None, encoder_width=None, encoder_depth=None,
        encoder_heads=None, num_registers=4, gaussian_grid=(16, 16), decoder_width=512, decoder_depth=8,
        decoder_heads=8, camera_iterations=4, camera_trunk_depth=4, sem_children=10, app_children=10,
        enc_mask="random", enc_mask_ratio=0.5, dec_mask="geometry", dec_mask_ratio=0.5, coarse_to_fine=True,
        local_gaussian_skip=True, camera_flow=False, camera_flow_temperature=0.02, sem_dim=64,
        teacher_sem_dim=512, init_depth=2.5, point_features=256, grad_checkpointing=False, pretrained_encoder=None,
    )


def load_unisplat(
    checkpoint: str,
    map_location: str | torch.device = "cpu",
    *,
    trust: bool = False,
    trust_hint: str = "pass trust=True to load_unisplat",
) -> UniSplat:
    """Rebuild a :class:`UniSplat` from a Lightning checkpoint of :class:`~unisplat.tasks.PretrainTask`, without
    the YAML: ``hyper_parameters['model_config']`` is the model's class-path tree (:attr:`UniSplat.config`), the
    weights are those under ``model.`` in its state dict. A first-build checkpoint (flat ``model_config``
    knobs) is migrated with :func:`migrate_first_build`. The file is read without running code from it
    (:func:`unisplat.safeload.load_torch_file`); ``trust=True`` (the user's explicit word, named by
    ``trust_hint`` in the refusal) allows full unpickling of a checkpoint that needs it. This is the one place
    a UniSplat checkpoint is loaded. The returned model's ``text_encoder_record`` is the checkpoint's
    ``text_encoder`` hyper-parameter (:mod:`unisplat.text.record`; None when it records none).
    """
    if not os.path.isfile(checkpoint):
        raise FileNotFoundError(f"load_unisplat: no checkpoint file at {checkpoint!r}")
    ckpt = load_torch_file(checkpoint, map_location, trust=trust, trust_hint=trust_hint)
    hparams = ckpt.get("hyper_parameters", {}) if isinstance(ckpt, dict) else {}
    config = hparams.get("model_config")
    if config is None or "state_dict" not in ckpt:
        raise KeyError(
            f"load_unisplat: {checkpoint!r} has no hyper_parameters['model_config'] and state_dict "
            "(not a PretrainTask checkpoint?)"
        )
    if not is_tree(config):
        try:
            config = migrate_first_build(dict(config))
        except ValueError as err:
            raise ValueError(
                f"load_unisplat: {checkpoint!r} holds a first-build model_config that "
                f"unisplat.models.unisplat.migrate_first_build cannot map: {err}"
            ) from err
    model = UniSplat.from_config(config)
    record = hparams.get("text_encoder")  # which query encoder matches its semantics (PretrainTask records it)
    model.text_encoder_record = dict(record) if isinstance(record, dict) else None
    state = {k.removeprefix("model."): t for k, t in ckpt["state_dict"].items() if k.startswith("model.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"load_unisplat: the weights in {checkpoint!r} do not fit the model its config describes "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    return model


__all__ = ["PART_NAMES", "VIEW_CHANNELS", "UniSplat", "decode_cameras", "load_unisplat", "migrate_first_build"]
