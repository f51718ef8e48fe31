"""The result files of an evaluation run: ``results.json`` (every number, the protocol, checkpoint, data and
git revision) and ``results.md`` (Table 1, Table A1 and Tables 3 / A3 layouts), via ``unisplat.metrics``."""

from __future__ import annotations

import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from unisplat.metrics import nvs_overlap_table, pose_auc_table, semantic_reconstruction_table
from unisplat.overlap import OVERLAP_TAGS

SCHEMA = "unisplat-eval-results-v1"
METHOD = "UniSplat"


def git_revision(path: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` of the checkout holding ``path`` (this package by default), else "unknown"."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    revision = done.stdout.strip()
    return revision if done.returncode == 0 and revision else "unknown"


def build_results(
    scores: Mapping[str, Any],
    protocol: Mapping[str, Any],
    checkpoint: str,
    data: Mapping[str, Any],
    model_config: Mapping[str, Any],
    scenes: list[dict[str, Any]],
) -> dict[str, Any]:
    """The content of ``results.json``: ``scores`` (from :class:`~unisplat.tasks.eval_scores.ProtocolScores`)
    next to everything needed to reproduce and read them."""
    return {
        "schema": SCHEMA,
        "checkpoint": str(checkpoint),
        "git_revision": git_revision(),
        "protocol": dict(protocol),
        "data": dict(data),
        "model_config": dict(model_config),
        "num_scenes": len(scenes),
        **scores,
        "scenes": scenes,
    }


def _with_depth(results: Mapping[str, Any], which: str) -> dict[str, Any]:
    """A Table 1 row whose source depth columns show the ``which`` depth (``rendered`` or ``point_head``)."""
    source = dict(results["source"])
    source["depth"] = results["source"]["depth"][which]
    return {**results, "source": source}


def _pose_rows(pose: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    for source, groups in pose.items():
        if groups is None:  # unavailable (PnP without OpenCV, or switched off)
            rows[source] = {g: None for g in (*OVERLAP_TAGS, "overall")}
        else:  # a tag without samples prints "–"
            rows[source] = {g: v for g, v in groups.items() if v["count"] > 0}
    return rows


def _nvs_row(results: Mapping[str, Any]) -> dict[str, Any]:
    """Table A1 cells: per overlap tag and on average (a tag without scenes prints "–")."""
    target = results["target"]
    row = {g: v for g, v in target["nvs_by_overlap"].items() if v["count"] > 0}
    if target["nvs"]["count"] > 0:
        row["average"] = target["nvs"]
    return row


def _data_name(data: Mapping[str, Any]) -> str:
    return str(data.get("test_index") or data.get("test_urls") or data.get("root") or "the test split")


def protocol_notes(results: Mapping[str, Any]) -> list[str]:
    """The statements the tables need: how targets were placed, depth alignment, LPIPS and PnP status."""
    p = results["protocol"]
    scale = {
        "baseline": "ratio of predicted to ground-truth context baseline",
        "depth": "median of rendered / ground-truth context depth",
    }[p["target_scale"]]
    notes = [
        f"{results['num_scenes']} scenes from {_data_name(results['data'])}; "
        f"checkpoint {results['checkpoint']} (git {results['git_revision'][:12]}).",
        f"Target views: ground-truth pose relative to context view 0, scaled by the {scale}, composed with "
        f"the predicted view-0 camera (C_final); ground-truth intrinsics.",
        "Target pose alignment: "
        + (
            f"on (NoPoSplat: frozen Gaussians, {p['pose_alignment_steps']} Adam steps, lr {p['pose_alignment_lr']}, "
            + ("MSE + LPIPS)." if results["lpips"] == "vgg" and p["pose_alignment_lpips_weight"] > 0 else "MSE only).")
            if p["pose_alignment"]
            else "off."
        ),
        f"Depth: {results['source']['depth']['align']} scale alignment per image; rows show the expected depth "
        f"of G_app and the point-head depth (z of P^v in C_final^v).",
        (
            f"OVSS: prompts {list(p['classes'])} through text encoder {p['text_encoder']!r}; cosine logits at H/2 "
            f"upsampled bilinearly; mIoU / Acc. as fractions; label 0 ignored."
            if p["text_encoder"] is not None
            else "OVSS: off (no text encoder)."
        ),
        "LPIPS: "
        + ("VGG." if results["lpips"] == "vgg" else "unavailable (no VGG-16 weights in $TORCH_HOME/hub/checkpoints)."),
        "PnP-RANSAC: "
        + (
            f"OpenCV, opacity > {p['pnp_min_opacity']}, inlier threshold {p['pnp_reprojection_px']} px, "
            f"{p['pnp_intrinsics']} intrinsics; G_geo reproduces C_coarse by construction."
            if p["pnp"] and p["pnp_available"]
            else ("off." if not p["pnp"] else "unavailable (opencv-python-headless is not installed).")
        ),
        "Recon. Time: feed-forward seconds per scene"
        + (" (CUDA synchronised)." if results["data"].get("device", "").startswith("cuda") else " (CPU)."),
    ]
    return notes


def results_markdown(results: Mapping[str, Any]) -> str:
    """``results.md``: Table 1 (two rows: ED of G_app and point-head depth), Table A1, Tables 3 / A3."""
    method = METHOD + (" + target pose alignment" if results["protocol"]["pose_alignment"] else "")
    table1 = semantic_reconstruction_table(
        {
            f"{method} (depth: ED of G_app)": _with_depth(results, "rendered"),
            f"{method} (depth: point head)": {"source": {"depth": results["source"]["depth"]["point_head"]}},
        }
    )
    table_a1 = nvs_overlap_table({method: _nvs_row(results)})
    table3 = pose_auc_table(_pose_rows(results["pose"]))
    notes = "\n".join(f"- {note}" for note in protocol_notes(results))
    return f"# UniSplat evaluation\n\n{table1}\n{table_a1}\n{table3}\n**Protocol**\n\n{notes}\n"


__all__ = ["build_results", "git_revision", "protocol_notes", "results_markdown"]
