"""Result files of an evaluation run: ``results.json`` (every number) and ``results.md`` (paper-layout tables).

Table cells read a row mapping by dotted key (``"source.ovss.miou"`` looks up ``row["source"]["ovss"]["miou"]``
or a flat ``row["source.ovss.miou"]``). A key that is absent prints "–" (not measured, as the paper's "-"),
``None`` prints "unavailable" (e.g. LPIPS without the VGG weights), NaN prints "nan", a string as is.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from unisplat.dotted import lookup
from unisplat.files import write_text_atomic
from unisplat.overlap import OVERLAP_TAGS

MISSING = "–"
UNAVAILABLE = "unavailable"

# Table 1 (tab:semantic_reconstruction): (group, column, key, decimals, unit suffix)
SEMANTIC_RECONSTRUCTION_COLUMNS = (
    ("", "Recon. Time ↓", "recon_time_s", 3, "s"),
    ("Source View OVSS", "mIoU ↑", "source.ovss.miou", 4, ""),
    ("Source View OVSS", "Acc. ↑", "source.ovss.acc", 4, ""),
    ("Source View DE", "rel ↓", "source.depth.rel", 2, ""),
    ("Source View DE", "τ ↑", "source.depth.tau", 2, ""),
    ("Target View OVSS", "mIoU ↑", "target.ovss.miou", 4, ""),
    ("Target View OVSS", "Acc. ↑", "target.ovss.acc", 4, ""),
    ("Target View NVS", "PSNR ↑", "target.nvs.psnr", 2, ""),
    ("Target View NVS", "SSIM ↑", "target.nvs.ssim", 4, ""),
    ("Target View NVS", "LPIPS ↓", "target.nvs.lpips", 4, ""),
)
NVS_METRICS = (("PSNR ↑", "psnr"), ("SSIM ↑", "ssim"), ("LPIPS ↓", "lpips"))


def to_jsonable(value: Any) -> Any:
    """Tensors, arrays, paths and tuples to JSON types; non-finite floats to the strings "nan", "inf", "-inf"."""
    if isinstance(value, (torch.Tensor, np.ndarray)):
        value = value.tolist()
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"to_jsonable: cannot write a value of type {type(value).__name__!r} to results.json")


def write_results(out_dir: str | os.PathLike, results: Mapping[str, Any], markdown: str) -> tuple[Path, Path]:
    """Write ``results.json`` and ``results.md`` into ``out_dir`` (created), each atomically; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(results), indent=2, allow_nan=False) + "\n"
    json_path, md_path = out / "results.json", out / "results.md"
    write_text_atomic(json_path, text)
    write_text_atomic(md_path, markdown if markdown.endswith("\n") else markdown + "\n")
    return json_path, md_path


def format_cell(row: Mapping[str, Any], key: str, decimals: int, suffix: str = "") -> str:
    """One table cell: a number with ``decimals`` places (and ``suffix``), or –/unavailable/nan/the string."""
    try:
        value = lookup(row, key)
    except KeyError:
        return MISSING
    if isinstance(value, torch.Tensor):
        value = value.item()
    if value is None:
        return UNAVAILABLE
    if isinstance(value, str):
        return value
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    return f"{float(value):.{decimals}f}{suffix}"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]], title: str, notes: Sequence[str]) -> str:
    lines = [f"**{title}**", ""] if title else []
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] + [" ---: "] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    lines += [""] + [f"- {note}" for note in notes] if notes else []
    return "\n".join(lines) + "\n"


def semantic_reconstruction_table(
    rows: Mapping[str, Mapping[str, Any]],
    title: str = "Semantic reconstruction (Table 1 layout)",
    notes: Sequence[str] = (),
) -> str:
    """Table 1 (``tab:semantic_reconstruction``): Recon. Time, Source View OVSS mIoU/Acc. and DE rel/τ,
    Target View OVSS mIoU/Acc. and NVS PSNR/SSIM/LPIPS, one row per method; ``notes`` are listed below."""
    header = ["Method"] + [f"{group} {name}".strip() for group, name, *_ in SEMANTIC_RECONSTRUCTION_COLUMNS]
    body = [
        [method] + [format_cell(row, key, dec, suffix) for _, _, key, dec, suffix in SEMANTIC_RECONSTRUCTION_COLUMNS]
        for method, row in rows.items()
    ]
    return _markdown(header, body, title, notes)


def detection_table(
    rows: Mapping[str, Mapping[str, Any]],
    thresholds: Sequence[float] = (0.25, 0.5),
    title: str = "3-D detection (EmbodiedScan layout)",
    notes: Sequence[str] = (),
) -> str:
    """mAP and mAR (×100) at each IoU threshold, one row per method; ``rows[method]`` holds the flat keys of
    :func:`~unisplat.metrics.det3d.detection_scores` (``mAP_0.25``, ``mAR_0.25``, ...)."""
    keys = [(f"AP{round(t * 100)} ↑", f"mAP_{t:.2f}") for t in thresholds]
    keys += [(f"AR{round(t * 100)} ↑", f"mAR_{t:.2f}") for t in thresholds]
    header = ["Method"] + [name for name, _ in keys]
    body = []
    for method, row in rows.items():
        scaled = {k: (100 * row[k] if isinstance(row.get(k), (int, float)) else row.get(k, None)) for _, k in keys
                  if k in row}
        body.append([method] + [format_cell(scaled, k, 2) for _, k in keys])
    return _markdown(header, body, title, notes)


def _grouped_table(
    rows: Mapping[str, Mapping[str, Any]],
    groups: Sequence[str],
    metrics: Sequence[tuple[str, str]],
    decimals: int,
    title: str,
    notes: Sequence[str],
) -> str:
    """One column per (group, metric); a row's cell is ``row[group][metric]``."""
    header = ["Method"] + [f"{group.capitalize()} {name}" for group in groups for name, _ in metrics]
    body = [
        [method] + [format_cell(row, f"{group}.{key}", decimals) for group in groups for _, key in metrics]
        for method, row in rows.items()
    ]
    return _markdown(header, body, title, notes)


def pose_auc_table(
    rows: Mapping[str, Mapping[str, Any]],
    thresholds: Sequence[float] = (5, 10, 20),
    groups: Sequence[str] = (*OVERLAP_TAGS, "overall"),
    title: str = "Relative pose AUC (Tables 3 / A3 layout)",
    notes: Sequence[str] = (),
) -> str:
    """Tables 3 / A3 (``tab:pose_estimation``, ``tab:pose_estimation_ablation``): AUC@thresholds per group,
    one row per pose source (C_final, C_coarse, PnP on G_geo / G_anchor / G_app).

    ``rows[source][group]`` is the AUC list of :func:`~unisplat.metrics.pose.pose_auc` (or
    ``{"auc": [...], ...}`` as :class:`~unisplat.metrics.pose.PoseAUC` computes it).
    """
    cells: dict[str, dict[str, dict[str, Any]]] = {}
    for source, row in rows.items():
        cells[source] = {}
        for group in groups:
            if group not in row:
                continue
            aucs = row[group]["auc"] if isinstance(row[group], Mapping) else row[group]
            if aucs is None:  # measured but unavailable (e.g. PnP without OpenCV)
                aucs = [None] * len(thresholds)
            if len(aucs) != len(thresholds):
                raise ValueError(
                    f"pose_auc_table: {source}/{group} has {len(aucs)} AUCs for thresholds {tuple(thresholds)}"
                )
            cells[source][group] = {f"{t:g}": a for t, a in zip(thresholds, aucs)}
    metrics = [(f"{t:g}° ↑", f"{t:g}") for t in thresholds]
    return _grouped_table(cells, groups, metrics, 3, title, notes)


def nvs_overlap_table(
    rows: Mapping[str, Mapping[str, Any]],
    groups: Sequence[str] = (*OVERLAP_TAGS, "average"),
    title: str = "Novel view synthesis by overlap (Table A1 layout)",
    notes: Sequence[str] = (),
) -> str:
    """Table A1 (``tab:rek_results``): PSNR/SSIM/LPIPS per overlap group; ``rows[method][group][metric]``."""
    return _grouped_table(rows, groups, NVS_METRICS, 3, title, notes)
