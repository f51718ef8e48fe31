"""The shared dataclasses (DESIGN §3): one per thing, shapes annotated with the vocabulary ``b v n c h w``.

Conventions: OpenCV camera axes (x right, y down, z forward), world-to-camera 4×4 ``viewmats``, pixel
intrinsics ``Ks`` with pixel centres at +0.5, quaternions wxyz (as gsplat), images float in [0, 1].
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable

from jaxtyping import Bool, Float, Int
from torch import Tensor


def _map_tensors(obj: Any, fn: Callable[[Tensor], Tensor]) -> Any:
    """Apply ``fn`` to every tensor inside (nested dataclasses, dicts, lists, tuples); other leaves pass."""
    if isinstance(obj, Tensor):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(
            obj, **{f.name: _map_tensors(getattr(obj, f.name), fn) for f in dataclasses.fields(obj) if f.init}
        )
    if isinstance(obj, dict):
        return {k: _map_tensors(v, fn) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_map_tensors(v, fn) for v in obj)
    return obj


class _TensorContainer:
    """``.to()``/``.detach()``/``.cpu()`` for dataclasses of tensors (Lightning moves batches with ``.to``)."""

    def to(self, *args: Any, **kwargs: Any):
        return _map_tensors(self, lambda t: t.to(*args, **kwargs))

    def detach(self):
        return _map_tensors(self, lambda t: t.detach())

    def cpu(self):
        return _map_tensors(self, lambda t: t.cpu())

    def detached_copy(self):
        """Detached clones of every tensor (made in the current grad mode, sharing nothing with the original)."""
        return _map_tensors(self, lambda t: t.detach().clone())


@dataclass
class Cameras(_TensorContainer):
    """Pinhole cameras of ``v`` views: world-to-camera extrinsics and pixel intrinsics at image size ``hw``."""

    viewmats: Float[Tensor, "b v 4 4"]
    Ks: Float[Tensor, "b v 3 3"]
    hw: tuple[int, int]

    def __post_init__(self) -> None:
        if self.viewmats.shape[-2:] != (4, 4) or self.Ks.shape[-2:] != (3, 3):
            raise ValueError(
                f"Cameras: viewmats must be [..., 4, 4] and Ks [..., 3, 3], got {tuple(self.viewmats.shape)} "
                f"and {tuple(self.Ks.shape)}"
            )
        if self.viewmats.shape[:-2] != self.Ks.shape[:-2]:
            raise ValueError(
                f"Cameras: viewmats {tuple(self.viewmats.shape)} and Ks {tuple(self.Ks.shape)} disagree on batch dims"
            )
        self.hw = (int(self.hw[0]), int(self.hw[1]))

    @property
    def num_views(self) -> int:
        return self.viewmats.shape[-3]

    def select(self, idx: slice | Tensor | list[int]) -> "Cameras":
        """The cameras of the views ``idx`` (indexing the view axis)."""
        return Cameras(self.viewmats[:, idx], self.Ks[:, idx], self.hw)


@dataclass
class Gaussians(_TensorContainer):
    """A batch of 3-D Gaussians. ``features`` holds the per-Gaussian channels rendered by name.

    ``view_ids`` is the view whose token produced each Gaussian and ``source_px`` the pixel (cell centre +
    offset) its G_geo ancestor was unprojected from; children inherit both from their parent.
    """

    means: Float[Tensor, "b n 3"]
    quats: Float[Tensor, "b n 4"]  # wxyz, need not be normalised
    scales: Float[Tensor, "b n 3"]  # activated, > 0
    opacities: Float[Tensor, "b n"]  # in (0, 1)
    features: dict[str, Float[Tensor, "b n c"]] = field(default_factory=dict)
    view_ids: Int[Tensor, "b n"] | None = None
    source_px: Float[Tensor, "b n 2"] | None = None

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[-2]


@dataclass
class RenderOutput(_TensorContainer):
    """Channels-first renders of ``v`` cameras: named feature maps, camera-z depth and accumulated alpha."""

    features: dict[str, Float[Tensor, "b v c h w"]]
    depth: Float[Tensor, "b v 1 h w"] | None
    alpha: Float[Tensor, "b v 1 h w"]


@dataclass
class Teacher(_TensorContainer):
    """Pseudo labels of a frozen teacher, re-expressed relative to the teacher's first context camera."""

    pose_enc: Float[Tensor, "b v 9"] | None = None  # VGGT absT_quaR_FoV encoding
    points: Float[Tensor, "b v h w 3"] | None = None  # in the first context view's frame, teacher scale
    conf: Float[Tensor, "b v h w"] | None = None
    sem: Float[Tensor, "b v c h2 w2"] | None = None  # dense features at H/2 × W/2


@dataclass
class Batch(_TensorContainer):
    """A collated batch of scene clips. Views are ordered context first (``n_context`` of them), then target.

    ``cameras`` are ground truth re-expressed relative to the first context view; they are for
    evaluation and tests only — the model never reads them. ``boxes`` and ``occupancy`` stay in the
    dataset's (gravity-aligned) world frame; ``world_from_model`` maps model-frame points (the first
    context camera's frame) into it: x_world = world_from_model · x_model
    (``geometry.boxes.boxes_to_model`` / ``boxes_to_world`` carry boxes across).
    """

    images: Float[Tensor, "b v 3 h w"]
    cameras: Cameras
    n_context: int
    view_ids: Int[Tensor, "b v"]  # index of each view inside its clip
    keys: list[str]
    depth: Float[Tensor, "b v h w"] | None = None  # metric, 0 = invalid
    labels: Int[Tensor, "b v h w"] | None = None  # class ids, 0 = ignore
    teacher: Teacher | None = None
    valid: Bool[Tensor, "b"] | None = None  # False for DDP padding repeats (metrics skip them)
    overlap: list[Any] | None = None  # per sample, from evaluation_index.json (float or tag)
    boxes: list[Float[Tensor, "m 10"]] | None = None  # 9-DoF boxes (centre, size, euler ZXY) + class id, world
    occupancy: list[Int[Tensor, "k 4"]] | None = None  # occupied voxels (i, j, k, label) of the world grid
    refer: list[list[dict]] | None = None  # grounding prompts per sample
    world_from_model: Float[Tensor, "b 4 4"] | None = None  # first context camera-to-world, dataset frame

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.images.shape[-2]), int(self.images.shape[-1])

    @property
    def num_views(self) -> int:
        return self.images.shape[1]

    def _views(self, idx: slice, n_context: int) -> "Batch":
        t = self.teacher
        teacher = None
        if t is not None:
            teacher = Teacher(
                **{
                    f.name: (getattr(t, f.name)[:, idx] if getattr(t, f.name) is not None else None)
                    for f in dataclasses.fields(t)
                }
            )
        return dataclasses.replace(
            self,
            images=self.images[:, idx],
            cameras=self.cameras.select(idx),
            n_context=n_context,
            view_ids=self.view_ids[:, idx],
            depth=None if self.depth is None else self.depth[:, idx],
            labels=None if self.labels is None else self.labels[:, idx],
            teacher=teacher,
        )

    def context(self) -> "Batch":
        """The context views only."""
        return self._views(slice(0, self.n_context), self.n_context)

    def target(self) -> "Batch":
        """The target views only (``n_context`` = 0)."""
        return self._views(slice(self.n_context, None), 0)


@dataclass
class ModelOutput(_TensorContainer):
    """Everything one UniSplat forward pass produces (DESIGN §5); renders are at the context views.

    ``pose_enc_coarse`` / ``pose_enc_final`` are the 9-d pose encodings of every refinement iteration of the
    two camera heads (what L_pose supervises); ``cameras_coarse`` / ``cameras_final`` are their last
    iterations decoded once, in fp32, at the input size (C_coarse and C_final of the paper) — every reader
    (objective, evaluation, pose sources, callbacks) takes the cameras from here.
    """

    pose_enc_coarse: list[Float[Tensor, "b v 9"]]  # every refinement iteration, last = final estimate
    pose_enc_final: list[Float[Tensor, "b v 9"]]
    cameras_coarse: Cameras  # C_coarse: pose_enc_coarse[-1] decoded
    cameras_final: Cameras  # C_final: pose_enc_final[-1] decoded
    g_geo: Gaussians
    importance: Float[Tensor, "b v 1 h w"] | None
    enc_mask: Bool[Tensor, "b v p"]  # True = masked
    dec_mask: Bool[Tensor, "b v p"]
    g_anchor: Gaussians
    g_sem: Gaussians
    g_app: Gaussians
    render_rgb: Float[Tensor, "b v 3 h w"]
    render_depth: Float[Tensor, "b v 1 h w"]
    render_sem: Float[Tensor, "b v 64 h w"]
    sem_expanded: Float[Tensor, "b v c h2 w2"]
    points: Float[Tensor, "b v h w 3"]
    points_conf: Float[Tensor, "b v h w"]
    tokens: Float[Tensor, "b v n c"]
    cls: Float[Tensor, "b c"]
    render_alpha: Float[Tensor, "b v 1 h w"] | None = None
    rgb_background: Float[Tensor, "b 3"] | None = None  # behind every RGB render (UniSplat background); None = black


__all__ = ["Cameras", "Gaussians", "RenderOutput", "Teacher", "Batch", "ModelOutput"]
