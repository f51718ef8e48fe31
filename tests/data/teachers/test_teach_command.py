"""``unisplat data teach``: rewriting shard sets atomically and resumably, and the agreement report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import plane_sample, write_set
from unisplat.cli import main
from unisplat.data.shards import iter_samples, read_index
from unisplat.data.synthetic import write_synthetic_split
from unisplat.data.teachers import OracleTeacher
from unisplat.data.teachers.teach import STATE_FILE


def _tars(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.tar"))}


@pytest.fixture
def synth_val(tmp_path) -> Path:
    return write_synthetic_split(tmp_path / "synth" / "val", "val", scenes=5, views=3, res=16, samples_per_shard=2)


@pytest.fixture
def plane_set(tmp_path) -> Path:
    """Three shards of fabricated clips whose teacher fields are not the oracle's (names 'oracle', sem random)."""
    samples = [plane_sample(f"plane_{i}", views=3, seed=i) for i in range(5)]
    for s in samples:
        s["teacher"]["names"], s["teacher"]["versions"] = "other+other", "1+1"
    write_set(tmp_path / "plane", "train", samples, samples_per_shard=2)
    return tmp_path / "plane"


def _kill_the_oracle_on_clip(monkeypatch, n: int):
    """Make the oracle raise on its n-th clip (a run killed midway); returns the real ``__call__``."""
    real_call, calls = OracleTeacher.__call__, {"n": 0}

    def dies(self, images, ground_truth=None):
        calls["n"] += 1
        if calls["n"] == n:
            raise RuntimeError("killed")
        return real_call(self, images, ground_truth)

    monkeypatch.setattr(OracleTeacher, "__call__", dies)
    return real_call


def test_teaching_the_synthetic_set_with_the_oracle_reproduces_its_shards_bit_for_bit(synth_val, tmp_path, capsys):
    main(["data", "teach", "--teacher", "oracle", str(synth_val), "--out", str(tmp_path / "taught"), "--batch", "2",
          "--no-progress"])
    assert "taught 5 clips with oracle" in capsys.readouterr().out
    assert _tars(tmp_path / "taught") == _tars(synth_val) and len(_tars(synth_val)) == 3
    index = read_index(tmp_path / "taught")
    assert index["teachers"] == {
        "geometry": {"name": "oracle", "version": "unisplat-synthetic-1", "fields": ["pose_enc", "points", "conf"]},
        "semantics": {"name": "builtin", "version": "builtin-sha256-boxmuller-v1-d64", "fields": ["sem"]},
    }
    assert (tmp_path / "taught" / "evaluation_index.json").read_text() == (synth_val / "evaluation_index.json").read_text()
    assert not (tmp_path / "taught" / STATE_FILE).exists()


def test_a_killed_in_place_run_resumes_to_the_same_bytes(plane_set, tmp_path, monkeypatch):
    original = _tars(plane_set)
    main(["data", "teach", "--teacher", "oracle", str(plane_set), "--out", str(tmp_path / "reference"), "--no-progress"])
    reference = _tars(tmp_path / "reference")
    assert reference != original

    real_call = _kill_the_oracle_on_clip(monkeypatch, 4)
    with pytest.raises(SystemExit, match="killed"):
        main(["data", "teach", "--teacher", "oracle", str(plane_set), "--no-progress"])
    now = _tars(plane_set)
    assert now["train-000000.tar"] == reference["train-000000.tar"]  # finished before the crash
    assert now["train-000001.tar"] == original["train-000001.tar"]  # untouched: the crash hit it mid-shard
    assert not list(plane_set.glob("*.tmp"))
    assert json.loads((plane_set / STATE_FILE).read_text())["done"] == ["train-000000.tar"]
    assert "teachers" not in read_index(plane_set)  # the index is rewritten last

    monkeypatch.setattr(OracleTeacher, "__call__", real_call)
    (plane_set / "train-000001.tar.tmp").write_bytes(b"left behind by a SIGKILL")
    main(["data", "teach", "--teacher", "oracle", str(plane_set), "--no-progress"])
    assert _tars(plane_set) == reference
    assert not (plane_set / STATE_FILE).exists() and not list(plane_set.glob("*.tmp"))
    assert read_index(plane_set)["teachers"]["geometry"]["name"] == "oracle"


def test_an_interrupted_run_of_another_teacher_is_not_silently_mixed_in(plane_set, tmp_path):
    (plane_set / STATE_FILE).write_text(json.dumps({"teachers": {"geometry": {"name": "vggt"}}, "done": ["x"]}))
    with pytest.raises(SystemExit, match="interrupted teach run .* rerun it the same way to finish it, or delete"):
        main(["data", "teach", "--teacher", "oracle", str(plane_set), "--no-progress"])


def test_a_killed_run_into_a_separate_out_leaves_no_index_and_resumes_only_with_the_same_storage(
        synth_val, tmp_path, monkeypatch):
    """OUT holding an older taught set: its index.json goes at the start, so a half-rewritten OUT never looks
    complete; a resumed run must store sem as the killed one did (no int8 and fp16 shards in one set)."""
    out = tmp_path / "taught"
    main(["data", "teach", "--teacher", "oracle", str(synth_val), "--out", str(out), "--no-progress"])
    assert (out / "index.json").is_file()
    real_call = _kill_the_oracle_on_clip(monkeypatch, 3)
    with pytest.raises(SystemExit, match="killed"):
        main(["data", "teach", "--teacher", "oracle", str(synth_val), "--out", str(out), "--sem-storage", "int8",
              "--no-progress"])
    assert not (out / "index.json").exists() and json.loads((out / STATE_FILE).read_text())["done"]
    monkeypatch.setattr(OracleTeacher, "__call__", real_call)
    with pytest.raises(SystemExit, match="interrupted teach run with --sem-storage int8"):
        main(["data", "teach", "--teacher", "oracle", str(synth_val), "--out", str(out), "--no-progress"])
    main(["data", "teach", "--teacher", "oracle", str(synth_val), "--out", str(out), "--sem-storage", "int8",
          "--no-progress"])
    assert read_index(out)["sem_storage"] == "int8" and not (out / STATE_FILE).exists()
    assert {s["teacher"]["sem"].dtype.name for s in iter_samples(sorted(map(str, out.glob("*.tar"))))} == {"int8"}


def test_geometry_of_one_teacher_and_semantics_of_another_coexist(synth_val, tmp_path):
    main(["data", "teach", "--teacher", "oracle", "--text-encoder", "none", str(synth_val), "--out",
          str(tmp_path / "geo"), "--no-progress"])
    before = {s["__key__"]: s["teacher"] for s in iter_samples(sorted(map(str, synth_val.glob("*.tar"))))}
    for s in iter_samples(sorted(map(str, (tmp_path / "geo").glob("*.tar")))):
        np.testing.assert_array_equal(s["teacher"]["sem"], before[s["__key__"]]["sem"])
        assert s["teacher"]["names"] == "oracle+builtin"
    index = read_index(tmp_path / "geo")
    assert index["teachers"]["semantics"]["name"] == "builtin" and index["sem_dim"] == 64


def test_a_teacher_on_a_set_without_the_fields_it_needs_fails_naming_them(tmp_path, capsys):
    samples = [plane_sample(f"plane_{i}", views=2, seed=i) for i in range(2)]
    for s in samples:
        del s["depth"]
    write_set(tmp_path / "nodepth", "train", samples)
    with pytest.raises(SystemExit, match=r"train-000000\.tar: sample 'plane_0': field 'depth': teacher 'oracle' needs"):
        main(["data", "teach", "--teacher", "oracle", str(tmp_path / "nodepth"), "--no-progress"])
    with pytest.raises(SystemExit, match="teacher 'oracle' takes no --weights"):
        main(["data", "teach", "--teacher", "oracle", "--weights", "w.pt", str(tmp_path / "nodepth")])


def test_a_teacher_on_a_set_with_too_few_views_fails_before_writing(plane_set):
    from unisplat.data.schema import SampleError
    from unisplat.data.teachers.teach import teach_set

    class SixViews(OracleTeacher):
        min_views = 6

    before = _tars(plane_set)
    with pytest.raises(SampleError, match=r"field 'meta.views': teacher 'oracle' needs at least 6 views per clip, got 3"):
        teach_set(plane_set, SixViews(), progress=False)
    assert _tars(plane_set) == before


def test_the_report_scores_the_oracle_as_perfect_and_a_perturbed_teacher_as_worse(synth_val, tmp_path, capsys):
    main(["data", "teach", "--report", str(synth_val), "--no-progress", "--json", str(tmp_path / "r.json")])
    out = capsys.readouterr().out
    assert "| AUC@5 | AUC@10 | AUC@20 |" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["clips"] == 5 and report["pairs"] == 10
    assert all(v > 0.9999 for v in report["pose_auc"].values())
    assert report["depth"]["rel"] < 0.05 and report["depth"]["tau"] == 100.0

    from unisplat.data.teachers.report import agreement_report

    class Tilted(OracleTeacher):
        """The oracle with view i's camera rotated by 3·i degrees about its optical axis."""

        def __call__(self, images, ground_truth=None):
            gt = dict(ground_truth)
            cams = gt["cams"].astype(np.float64).copy()
            for i in range(1, len(cams)):
                a = np.deg2rad(3.0 * i)
                R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
                cams[i, :3] = R @ cams[i, :3]
            gt["cams"] = cams.astype(np.float32)
            return super().__call__(images, gt)

    tilted = agreement_report(synth_val, Tilted(text_encoder="none"), progress=False)
    assert tilted["rotation_error_deg_median"] == pytest.approx(4.5, abs=1.6)  # 3° and 6° errors
    assert tilted["pose_auc"]["5"] < 0.5 < tilted["pose_auc"]["20"] < 1
    assert tilted["depth"]["tau"] == 100.0  # depth along each (rotated) camera's own axis is unchanged


def test_the_report_needs_teacher_fields_or_a_teacher(plane_set, tmp_path):
    samples = [plane_sample("plane_0", views=2)]
    del samples[0]["teacher"]
    write_set(tmp_path / "bare", "train", samples)
    with pytest.raises(SystemExit, match="no teacher geometry to score"):
        main(["data", "teach", "--report", str(tmp_path / "bare"), "--no-progress"])


def test_teach_help_answers_without_importing_torch():
    import subprocess
    import sys

    code = ("import sys; from unisplat.cli import main\ntry:\n    main(['data', 'teach', '--help'])\n"
            "except SystemExit:\n    pass\nprint('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "--teacher" in out and "--report" in out and out.strip().endswith("False")
