"""The UniSplat pretraining objective (eq. 13, DESIGN §5.8).

L_total = λ_rgb·L_rgb + λ_sem·L_sem + λ_geo·L_geo + λ_recalib·L_recalib + λ_imp·L_imp with
L_rgb = L1 + λ_LPIPS·LPIPS, L_geo = λ_pose·L_pose + λ_point·L_point and
L_recalib = λ_recalib_geo·L_recalib_geo + L_recalib_sem (+ λ_recalib_geom·L_recalib_geom when enabled).
"""

from __future__ import annotations

from torch import Tensor, nn

from unisplat.losses.geometric import iterative_pose_loss, point_loss
from unisplat.losses.importance import geometry_richness, importance_loss, teacher_depth
from unisplat.losses.photometric import PerceptualLoss, photometric_l1
from unisplat.losses.recalibration import (
    RECALIB_MODES,
    RecalibMode,
    recalibration_depth,
    recalibration_geo_from,
    recalibration_sem_from,
    reproject,
)
from unisplat.losses.semantic import semantic_distillation
from unisplat.registry import LOSSES
from unisplat.types import Batch, ModelOutput


@LOSSES.register("unisplat")
class UniSplatObjective(nn.Module):
    """Every term of the UniSplat loss, each logged separately under ``loss/<term>``.

    A term whose ``use_*`` switch is False is neither computed nor logged. LPIPS is computed only when
    ``use_rgb and use_lpips and lambda_rgb > 0 and lambda_lpips > 0``. "w/o self-sup." is
    ``lambda_rgb=0, lambda_lpips=0`` (or ``use_rgb=False``).

    Args:
        lambda_rgb: weight of L_rgb.
        lambda_lpips: weight of LPIPS(VGG) inside L_rgb (needs the VGG weights; 0 on CPU configs).
        lambda_sem: weight of L_sem.
        lambda_geo: weight of L_geo.
        lambda_pose: weight of L_pose inside L_geo.
        lambda_point: weight of L_point inside L_geo (the paper's config: 1.5; its text: 1.0).
        lambda_recalib: weight of L_recalib.
        lambda_recalib_geo: weight of L_recalib_geo inside L_recalib.
        lambda_recalib_geom: weight of the optional point-map/rendered-depth term inside L_recalib
            (the config's 0.001; only used when ``use_recalib_geom``).
        lambda_imp: weight of L_imp (trains the coarse Gaussians' importance β).
        pose_gamma: iteration decay γ of L_pose (weights γ^(n−i−1)).
        huber_delta: δ of L_pose's Huber loss.
        recalib_mode: ``"cross"`` (all ordered view pairs, including v = u) or ``"same"`` (v = u, eq. 10).
        recalib_depth_tol: relative depth tolerance of the recalibration occlusion test.
        recalib_pose_grad: let the recalibration terms' gradients reach the predicted cameras C_final (DESIGN).
            False detaches C_final inside L_recalib (points and renders still learn from it), so the cameras
            learn from L_pose and the renders only — on the tiny CPU budget the recalibration's camera gradient
            is ~25× L_pose's at initialisation and keeps the camera heads at the mean pose (tiny.yaml).
        importance_quantile: the quantile of |∇d̃| that maps to 1 in the importance target.
        use_rgb: compute L_rgb (the L1 part, plus LPIPS when ``use_lpips``).
        use_lpips: include LPIPS in L_rgb.
        use_sem: compute L_sem (needs ``batch.teacher.sem``).
        use_pose: compute L_pose (needs ``batch.teacher.pose_enc``).
        use_point: compute L_point (needs ``batch.teacher.points`` and ``conf``).
        use_recalib_geo: compute L_recalib_geo.
        use_recalib_sem: compute L_recalib_sem.
        use_recalib_geom: compute the optional λ_recalib_geom term.
        use_imp: compute L_imp (needs ``output.importance`` and teacher points + pose).
        lpips_random_backbone: build LPIPS with a random VGG (offline tests of the loss path only).
    """

    def __init__(
        self,
        lambda_rgb: float = 1.0,
        lambda_lpips: float = 0.05,
        lambda_sem: float = 0.3,
        lambda_geo: float = 1.2,
        lambda_pose: float = 10.0,
        lambda_point: float = 1.5,
        lambda_recalib: float = 1.0,
        lambda_recalib_geo: float = 0.5,
        lambda_recalib_geom: float = 0.001,
        lambda_imp: float = 0.1,
        pose_gamma: float = 0.6,
        huber_delta: float = 1.0,
        recalib_mode: RecalibMode = "cross",
        recalib_depth_tol: float = 0.05,
        recalib_pose_grad: bool = True,
        importance_quantile: float = 0.99,
        use_rgb: bool = True,
        use_lpips: bool = True,
        use_sem: bool = True,
        use_pose: bool = True,
        use_point: bool = True,
        use_recalib_geo: bool = True,
        use_recalib_sem: bool = True,
        use_recalib_geom: bool = False,
        use_imp: bool = True,
        lpips_random_backbone: bool = False,
    ) -> None:
        super().__init__()
        if recalib_mode not in RECALIB_MODES:
            raise ValueError(f"UniSplatObjective: recalib_mode must be one of {RECALIB_MODES}, got {recalib_mode!r}")
        self.weights = {
            "rgb": float(lambda_rgb), "lpips": float(lambda_lpips), "sem": float(lambda_sem),
            "geo": float(lambda_geo), "pose": float(lambda_pose), "point": float(lambda_point),
            "recalib": float(lambda_recalib), "recalib_geo": float(lambda_recalib_geo),
            "recalib_geom": float(lambda_recalib_geom), "imp": float(lambda_imp),
        }  # fmt: skip
        for name, value in self.weights.items():
            if value < 0:
                raise ValueError(f"UniSplatObjective: lambda_{name} must be >= 0, got {value}")
        self.pose_gamma, self.huber_delta = float(pose_gamma), float(huber_delta)
        self.recalib_mode: RecalibMode = recalib_mode
        self.recalib_depth_tol, self.importance_quantile = float(recalib_depth_tol), float(importance_quantile)
        self.recalib_pose_grad = bool(recalib_pose_grad)
        self.use = {
            "rgb": use_rgb, "sem": use_sem, "pose": use_pose, "point": use_point, "recalib_geo": use_recalib_geo,
            "recalib_sem": use_recalib_sem, "recalib_geom": use_recalib_geom, "imp": use_imp,
        }  # fmt: skip
        self.use["lpips"] = bool(use_rgb and use_lpips and lambda_rgb > 0 and lambda_lpips > 0)
        self.perceptual = PerceptualLoss(random_backbone=lpips_random_backbone)

    def check_ready(self) -> None:
        """Raise before training when a needed resource is missing (the LPIPS VGG weights)."""
        if self.use["lpips"]:
            self.perceptual.check_ready()

    @staticmethod
    def _teacher(batch: Batch, field: str, switch: str) -> Tensor:
        value = None if batch.teacher is None else getattr(batch.teacher, field)
        if value is None:
            raise ValueError(
                f"UniSplatObjective: {switch}=True needs batch.teacher.{field}, which is missing; "
                f"provide teacher labels in the shards or set {switch}=False"
            )
        return value

    def terms(self, output: ModelOutput, batch: Batch) -> dict[str, Tensor]:
        """Every enabled term, unweighted, plus the recalibration valid fraction under ``recalib_valid``."""
        out: dict[str, Tensor] = {}
        if self.use["rgb"]:
            out["l1"] = photometric_l1(output.render_rgb, batch.images)
        if self.use["lpips"]:
            out["lpips"] = self.perceptual(output.render_rgb, batch.images)
        if self.use["sem"]:
            out["sem"], _ = semantic_distillation(output.sem_expanded, self._teacher(batch, "sem", "use_sem"))
        if self.use["pose"]:
            target = self._teacher(batch, "pose_enc", "use_pose")
            out["pose"] = sum(
                iterative_pose_loss(cams, target, self.pose_gamma, self.huber_delta)
                for cams in (output.pose_enc_coarse, output.pose_enc_final)
            )
        if self.use["point"]:
            out["point"] = point_loss(
                output.points, output.points_conf,
                self._teacher(batch, "points", "use_point"), self._teacher(batch, "conf", "use_point"),
            )  # fmt: skip
        out.update(self._recalibration_terms(output, batch))
        if self.use["imp"]:
            out["imp"] = self._importance_term(output, batch)
        return out

    def _recalibration_terms(self, output: ModelOutput, batch: Batch) -> dict[str, Tensor]:
        if not (self.use["recalib_geo"] or self.use["recalib_sem"] or self.use["recalib_geom"]):
            return {}
        cams = output.cameras_final if self.recalib_pose_grad else output.cameras_final.detach()
        if cams.hw != batch.hw:
            raise ValueError(f"UniSplatObjective: C_final is decoded at {cams.hw}, the batch images are {batch.hw}")
        viewmats, Ks = cams.viewmats, cams.Ks
        out: dict[str, Tensor] = {}
        if self.use["recalib_geo"] or self.use["recalib_sem"]:
            reproj = reproject(
                output.points, viewmats, Ks, output.render_depth.detach(), self.recalib_mode, self.recalib_depth_tol
            )
            out["recalib_valid"] = reproj.valid_fraction
            if self.use["recalib_geo"]:
                out["recalib_geo"] = recalibration_geo_from(reproj, output.render_rgb, batch.images)
            if self.use["recalib_sem"]:
                out["recalib_sem"] = recalibration_sem_from(reproj, output.render_sem)
        if self.use["recalib_geom"]:
            out["recalib_geom"] = recalibration_depth(output.points, viewmats, Ks, output.render_depth)
        return out

    def _importance_term(self, output: ModelOutput, batch: Batch) -> Tensor:
        if output.importance is None:
            raise ValueError(
                "UniSplatObjective: use_imp=True needs output.importance (J rendered from G_geo); "
                "render it or set use_imp=False"
            )
        depth = teacher_depth(
            self._teacher(batch, "points", "use_imp"), self._teacher(batch, "pose_enc", "use_imp"), batch.hw
        )
        target, valid = geometry_richness(depth, self.importance_quantile)
        return importance_loss(output.importance, target, valid)

    def combine(self, terms: dict[str, Tensor]) -> dict[str, Tensor]:
        """The weighted groups L_rgb, L_geo, L_recalib (those with a computed member) and L_total."""
        w = self.weights
        zero = next(iter(terms.values())).new_zeros(())
        members = {
            "rgb": {"l1": 1.0, "lpips": w["lpips"]},
            "geo": {"pose": w["pose"], "point": w["point"]},
            "recalib": {"recalib_geo": w["recalib_geo"], "recalib_sem": 1.0, "recalib_geom": w["recalib_geom"]},
        }
        groups: dict[str, Tensor] = {}
        for group, parts in members.items():
            present = [weight * terms[name] for name, weight in parts.items() if name in terms]
            if present:
                groups[group] = sum(present, zero)
        top = {"rgb": groups.get("rgb"), "sem": terms.get("sem"), "geo": groups.get("geo"),
               "recalib": groups.get("recalib"), "imp": terms.get("imp")}  # fmt: skip
        groups["total"] = sum((w[name] * value for name, value in top.items() if value is not None), zero)
        return groups

    def forward(self, output: ModelOutput, batch: Batch) -> tuple[Tensor, dict[str, Tensor]]:
        """``(L_total, logs)``; logs hold every computed term and group, detached, as ``loss/<name>``."""
        terms = self.terms(output, batch)
        if not terms:
            raise ValueError("UniSplatObjective: every loss term is switched off; enable at least one")
        groups = self.combine(terms)
        logs = {f"loss/{k}": v.detach() for k, v in terms.items() if k != "recalib_valid"}
        logs.update({f"loss/{k}": v.detach() for k, v in groups.items()})
        if "recalib_valid" in terms:
            logs["recalib/valid_fraction"] = terms["recalib_valid"].detach()
        return groups["total"], logs
