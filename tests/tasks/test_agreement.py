"""Model and data settings that must agree fail at set-up, naming both sides."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from unisplat.data.schema import SCHEMA_VERSION
from unisplat.tasks.agreement import check_model_data

MODEL = SimpleNamespace(image_size=(32, 32), teacher_sem_dim=16)


def _data(tmp_path, image_size=None, sem_dim=16, height=32):
    split = tmp_path / "train"
    split.mkdir(exist_ok=True)
    index = {"schema_version": SCHEMA_VERSION, "samples": 1, "shards": [], "classes": [], "views": 4,
             "height": height, "width": height, "sem_dim": sem_dim}  # fmt: skip
    (split / "index.json").write_text(json.dumps(index))
    return SimpleNamespace(root=str(tmp_path), image_size=image_size)


def test_agreeing_settings_pass(tmp_path):
    check_model_data(MODEL, _data(tmp_path, image_size=(32, 32)), "train", needs_teacher_sem=True)
    check_model_data(MODEL, _data(tmp_path), "train", needs_teacher_sem=True)  # the shards' own resolution
    check_model_data(MODEL, SimpleNamespace(image_size=None), "train", needs_teacher_sem=True)  # nothing to compare


def test_image_size_mismatch_names_both_sides(tmp_path):
    with pytest.raises(ValueError, match=r"image_size \[32, 32\] differs from the DataModule's image_size \[64, 64\]"):
        check_model_data(MODEL, _data(tmp_path, image_size=(64, 64)), "train", needs_teacher_sem=False)
    with pytest.raises(ValueError, match=r"image_size \[32, 32\] differs from the shards' native size \[48, 48\]"):
        check_model_data(MODEL, _data(tmp_path, height=48), "train", needs_teacher_sem=False)


def test_teacher_width_mismatch_names_both_sides_only_when_l_sem_reads_it(tmp_path):
    data = _data(tmp_path, image_size=(32, 32), sem_dim=64)
    with pytest.raises(ValueError, match=r"teacher_sem_dim is 16 but the teacher features of .*train are 64-d"):
        check_model_data(MODEL, data, "train", needs_teacher_sem=True)
    check_model_data(MODEL, data, "train", needs_teacher_sem=False)
