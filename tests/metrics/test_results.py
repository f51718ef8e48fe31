import json
from pathlib import Path

import numpy as np
import pytest
import torch

from unisplat.metrics import nvs_overlap_table, pose_auc_table, semantic_reconstruction_table, write_results

OURS = {  # the paper's numbers for its own row of Table 1, as a protocol would report them
    "recon_time_s": 0.041,
    "source": {"ovss": {"miou": torch.tensor(0.5563), "acc": 0.8277}, "depth": {"rel": 3.1, "tau": 69.13}},
    "target": {"ovss": {"miou": 0.5625, "acc": 0.8334}, "nvs": {"psnr": 25.65, "ssim": 0.8782, "lpips": 0.1353}},
}


def _cells(markdown: str, row_label: str) -> list[str]:
    line = next(line for line in markdown.splitlines() if line.startswith(f"| {row_label} |"))
    return [cell.strip() for cell in line.strip("|").split("|")][1:]


def test_write_results_writes_both_files_with_every_number(tmp_path):
    results = {
        "protocol": {"align": "median", "checkpoint": Path("/ckpt/last.ckpt")},
        "nvs": {"psnr": torch.tensor(float("inf")), "ssim": np.float32(0.5), "lpips": None},
        "pose": {"auc": [0.5, float("nan")], "per_image": torch.arange(3), "shape": (2, 3)},
    }
    json_path, md_path = write_results(tmp_path / "run", results, "| a |")
    assert json.loads(json_path.read_text()) == {
        "protocol": {"align": "median", "checkpoint": "/ckpt/last.ckpt"},
        "nvs": {"psnr": "inf", "ssim": 0.5, "lpips": None},
        "pose": {"auc": [0.5, "nan"], "per_image": [0, 1, 2], "shape": [2, 3]},
    }
    assert md_path.read_text() == "| a |\n"
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["results.json", "results.md"]  # no temp files


def test_write_results_fails_before_touching_existing_files(tmp_path):
    write_results(tmp_path, {"psnr": 20.0}, "old\n")
    with pytest.raises(TypeError, match="cannot write a value of type .object."):
        write_results(tmp_path, {"psnr": object()}, "new\n")
    assert json.loads((tmp_path / "results.json").read_text()) == {"psnr": 20.0}
    assert (tmp_path / "results.md").read_text() == "old\n"


def test_semantic_reconstruction_table_in_table_one_layout():
    rows = {
        "Ours": OURS,
        "Ours (no VGG weights)": {"target.nvs.psnr": 24.0, "target.nvs.lpips": None},  # flat keys work too
    }
    markdown = semantic_reconstruction_table(rows, notes=["depth: median alignment"])
    header = [cell.strip() for cell in markdown.splitlines()[2].strip("|").split("|")]
    assert header == [
        "Method", "Recon. Time ↓", "Source View OVSS mIoU ↑", "Source View OVSS Acc. ↑", "Source View DE rel ↓",
        "Source View DE τ ↑", "Target View OVSS mIoU ↑", "Target View OVSS Acc. ↑", "Target View NVS PSNR ↑",
        "Target View NVS SSIM ↑", "Target View NVS LPIPS ↓",
    ]
    assert _cells(markdown, "Ours") == [
        "0.041s", "0.5563", "0.8277", "3.10", "69.13", "0.5625", "0.8334", "25.65", "0.8782", "0.1353"
    ]
    assert _cells(markdown, "Ours (no VGG weights)") == ["–"] * 7 + ["24.00", "–", "unavailable"]
    assert markdown.rstrip().endswith("- depth: median alignment")


def test_pose_auc_table_per_overlap_tag_with_sources_as_rows():
    rows = {
        "C_final": {
            "small": {"auc": [0.1, 0.2, 0.3], "count": 2},
            "large": [0.5, 0.6, 0.7],
            "overall": {"auc": [0.607, 0.748, 0.842], "count": 5},
        },
        "PnP G_app": {"overall": None},  # e.g. OpenCV not installed
    }
    markdown = pose_auc_table(rows)
    assert "| Method | Small 5° ↑ | Small 10° ↑ | Small 20° ↑ | Medium 5° ↑" in markdown
    assert _cells(markdown, "C_final") == ["0.100", "0.200", "0.300", "–", "–", "–", "0.500", "0.600", "0.700",
                                          "0.607", "0.748", "0.842"]
    assert _cells(markdown, "PnP G_app") == ["–"] * 9 + ["unavailable"] * 3
    with pytest.raises(ValueError, match="2 AUCs for thresholds"):
        pose_auc_table({"C_final": {"overall": [0.1, 0.2]}})


def test_nvs_overlap_table_in_table_a1_layout():
    rows = {"Ours": {g: {"psnr": 22.765, "ssim": 0.789, "lpips": 0.205} for g in ("small", "medium", "large")}}
    rows["Ours"]["average"] = {"psnr": float("nan"), "ssim": 0.843, "lpips": None}
    markdown = nvs_overlap_table(rows)
    assert _cells(markdown, "Ours") == ["22.765", "0.789", "0.205"] * 3 + ["nan", "0.843", "unavailable"]
