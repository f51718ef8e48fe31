"""The UniSplat pretraining objective (eq. 13, DESIGN §5.8).

L_total = λ_rgb·L_rgb + λ_sem·L_sem + λ_geo·L_geo + λ_recalib·L_recalib + λ_imp·L_imp with
L_rgb = L1 + λ_LPIPS·LPIPS, L_geo = λ_pose·L_pose + λ_point·L_point and
L_recalib = λ_recalib_geo·L_recalib_geo + λ_recalib_sem·L_recalib_sem + λ_recalib_depth·L_recalib_depth
(the last is the config's optional point-map / rendered-depth term, off by default). A weight of 0 turns a
term off.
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
from unisplat.types import Batch, ModelOutput


class UniSplatObjective(nn.Module):
    """Every term of the UniSplat loss, each logged separately under ``loss/<term>``.

    A weight of 0 turns its term off: a term is computed (and logged) only when its weight and the weight of
    its group are > 0 — e.g. "w/o self-sup." is ``lambda_rgb=0``, "w/o L_geo" ``lambda_geo=0``, "w/o
    L_recalib" ``lambda_recalib_geo=lambda_recalib_sem=0``. Every term needs the teacher fields it reads.

    Args:
        lambda_rgb: weight of L_rgb (its L1 part; LPIPS inside it by ``lambda_lpips``).
        lambda_lpips: weight of LPIPS(VGG) inside L_rgb (needs the VGG weights; 0 on CPU configs).
        lambda_sem: weight of L_sem (needs ``batch.teacher.sem``).
        lambda_geo: weight of L_geo.
        lambda_pose: weight of L_pose inside L_geo (needs ``batch.teacher.pose_enc``).
        lambda_point: weight of L_point inside L_geo (the paper's config: 1.5; its text: 1.0; needs teacher
            points and confidence).
        lambda_recalib: weight of L_recalib.
        lambda_recalib_geo: weight of the geometric recalibration L_recalib_geo (eq. 10) inside L_recalib.
        lambda_recalib_sem: weight of the semantic recalibration L_recalib_sem (eq. 11) inside L_recalib.
        lambda_recalib_depth: weight of the point-map/rendered-depth agreement inside L_recalib (the paper's
            config lists 0.001 for it; 0 = off by default).
        lambda_imp: weight of L_imp (trains the coarse Gaussians' importance β; needs teacher points + pose).
        pose_gamma: iteration decay γ of L_pose (weights γ^(n−i−1)).
        huber_delta: δ of L_pose's Huber loss.
        recalib_mode: ``"cross"`` (all ordered view pairs, including v = u) or ``"same"`` (v = u, eq. 10).
        recalib_depth_tol: relative depth tolerance of the recalibration occlusion test.
        recalib_pose_grad: let the recalibration terms' gradients reach the predicted cameras C_final (DESIGN).
            False detaches C_final inside L_recalib (points and renders still learn from it), so the cameras
            learn from L_pose and the renders only — on the tiny CPU budget the recalibration's camera gradient
            is ~25× L_pose's at initialisation and keeps the camera heads at the mean pose (tiny.yaml).
        importance_quantile: the quantile of |∇d̃| that maps to 1 in the importance target.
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
        lambda_recalib_sem: float = 1.0,
        lambda_recalib_depth: float = 0.0,
        lambda_imp: float = 0.1,
        pose_gamma: float = 0.6,
        huber_delta: float = 1.0,
        recalib_mode: RecalibMode = "cross",
        recalib_depth_tol: float = 0.05,
        recalib_pose_grad: bool = True,
        importance_quantile: float = 0.99,
        lpips_random_backbone: bool = False,
    ) -> None:
        super().__init__()
        if recalib_mode not in RECALIB_MODES:
            raise ValueError(f"UniSplatObjective: recalib_mode must be one of {RECALIB_MODES}, got {recalib_mode!r}")
        self.weights = {
            "rgb": float(lambda_rgb), "lpips": float(lambda_lpips), "sem": float(lambda_sem),
            "geo": float(lambda_geo), "pose": float(lambda_pose), "point": float(lambda_point),
            "recalib": float(lambda_recalib), "recalib_geo": float(lambda_recalib_geo),
            "recalib_sem": float(lambda_recalib_sem), "recalib_depth": float(lambda_recalib_depth),
            "imp": float(lambda_imp),
        }  # fmt: skip
        for name, value in self.weights.items():
            if not value >= 0:
                raise ValueError(f"UniSplatObjective: lambda_{name} must be >= 0, got {value}")
        self.pose_gamma, self.huber_delta = float(pose_gamma), float(huber_delta)
        self.recalib_mode: RecalibMode = recalib_mode
        self.recalib_depth_tol, self.importance_quantile = float(recalib_depth_tol), float(importance_quantile)
        self.recalib_pose_grad = bool(recalib_pose_grad)
        w = self.weights
        group = {"rgb": "rgb", "lpips": "rgb", "sem": "sem", "pose": "geo", "point": "geo", "recalib_geo": "recalib",
                 "recalib_sem": "recalib", "recalib_depth": "recalib", "imp": "imp"}  # fmt: skip
        # term -> computed? (its own weight and its group's weight > 0; L1 is L_rgb's own part)
        self.active = {t: w[g] > 0 and (w[t] > 0 or t == "rgb") for t, g in group.items()}
        self.perceptual = PerceptualLoss(random_backbone=lpips_random_backbone)

    def check_ready(self) -> None:
        """Raise before training when a needed resource is missing (the LPIPS VGG weights)."""
        if self.active["lpips"]:
            self.perceptual.check_ready()

    @staticmethod
    def _teacher(batch: Batch, field: str, weight: str) -> Tensor:
        value = None if batch.teacher is None else getattr(batch.teacher, field)
        if value is None:
            raise ValueError(
                f"UniSplatObjective: {weight} > 0 needs batch.teacher.{field}, which is missing; "
                f"provide teacher labels in the shards or set {weight}=0"
            )
        return value

    def terms(self, output: ModelOutput, batch: Batch) -> dict[str, Tensor]:
        """Every active term, unweighted, plus the recalibration valid fraction under ``recalib_valid``."""
        on = self.active
        out: dict[str, Tensor] = {}
        if on["rgb"]:
            out["l1"] = photometric_l1(output.render_rgb, batch.images)
        if on["lpips"]:
            out["lpips"] = self.perceptual(output.render_rgb, batch.images)
        if on["sem"]:
            out["sem"], _ = semantic_distillation(output.sem_expanded, self._teacher(batch, "sem", "lambda_sem"))
        if on["pose"]:
            target = self._teacher(batch, "pose_enc", "lambda_pose")
            out["pose"] = sum(
                iterative_pose_loss(cams, target, self.pose_gamma, self.huber_delta)
                for cams in (output.pose_enc_coarse, output.pose_enc_final)
            )
        if on["point"]:
            out["point"] = point_loss(
                output.points, output.points_conf,
                self._teacher(batch, "points", "lambda_point"), self._teacher(batch, "conf", "lambda_point"),
            )  # fmt: skip
        out.update(self._recalibration_terms(output, batch))
        if on["imp"]:
            out["imp"] = self._importance_term(output, batch)
        return out

    def _recalibration_terms(self, output: ModelOutput, batch: Batch) -> dict[str, Tensor]:
        on = self.active
        if not (on["recalib_geo"] or on["recalib_sem"] or on["recalib_depth"]):
            return {}
        cams = output.cameras_final if self.recalib_pose_grad else output.cameras_final.detach()
        if cams.hw != batch.hw:
            raise ValueError(f"UniSplatObjective: C_final is decoded at {cams.hw}, the batch images are {batch.hw}")
        viewmats, Ks = cams.viewmats, cams.Ks
        out: dict[str, Tensor] = {}
        if on["recalib_geo"] or on["recalib_sem"]:
            reproj = reproject(
                output.points, viewmats, Ks, output.render_depth.detach(), self.recalib_mode, self.recalib_depth_tol
            )
            out["recalib_valid"] = reproj.valid_fraction
            if on["recalib_geo"]:
                out["recalib_geo"] = recalibration_geo_from(reproj, output.render_rgb, batch.images)
            if on["recalib_sem"]:
                out["recalib_sem"] = recalibration_sem_from(reproj, output.render_sem)
        if on["recalib_depth"]:
            out["recalib_depth"] = recalibration_depth(output.points, viewmats, Ks, output.render_depth)
        return out

    def _importance_term(self, output: ModelOutput, batch: Batch) -> Tensor:
        if output.importance is None:
            raise ValueError(
                "UniSplatObjective: lambda_imp > 0 needs output.importance (J rendered from G_geo); "
                "render it or set lambda_imp=0"
            )
        depth = teacher_depth(
            self._teacher(batch, "points", "lambda_imp"), self._teacher(batch, "pose_enc", "lambda_imp"), batch.hw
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
            "recalib": {"recalib_geo": w["recalib_geo"], "recalib_sem": w["recalib_sem"],
                        "recalib_depth": w["recalib_depth"]},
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
            raise ValueError("UniSplatObjective: every loss weight is 0; give at least one term a weight > 0")
        groups = self.combine(terms)
        logs = {f"loss/{k}": v.detach() for k, v in terms.items() if k != "recalib_valid"}
        logs.update({f"loss/{k}": v.detach() for k, v in groups.items()})
        if "recalib_valid" in terms:
            logs["recalib/valid_fraction"] = terms["recalib_valid"].detach()
        return groups["total"], logs
