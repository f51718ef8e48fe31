"""The ``vggt`` teacher: loading weights safely, the optional package, batching through a VGGT-format model,
and (with the package installed) the official model's code path."""

from __future__ import annotations

import importlib.util
import pickle

import numpy as np
import pytest
import torch

from teacher_scenes import perfect_vggt_outputs, room
from unisplat.data.synthetic.generate import render_views, single_thread
from unisplat.data.teachers import TEACHERS, VGGTTeacher
from unisplat.data.teachers.vggt import VGGT_HINT, load_state_dict
from unisplat.safeload import UnsafeFileError
from unisplat.data.teachers.vggt_convert import preprocess_images, vggt_frame, vggt_to_shard_fields

HAS_VGGT = importlib.util.find_spec("vggt") is not None


class PerfectVGGT(torch.nn.Module):
    """Answers VGGT's forward with the outputs an exact VGGT would give for clips it was told about."""

    def __init__(self, clips: dict[bytes, tuple[torch.Tensor, ...]]) -> None:
        super().__init__()
        self.clips = clips
        self.calls: list[tuple[tuple[int, ...], torch.dtype]] = []

    def forward(self, images):
        self.calls.append((tuple(images.shape), images.dtype))
        outs = [self.clips[clip.numpy().tobytes()] for clip in images]
        return {name: torch.cat([o[i] for o in outs]) for i, name in enumerate(("pose_enc", "depth", "depth_conf"))}


def _clip(seed: int, hw=(32, 48)):
    layout, viewmats, Ks = room(seed, views=2, hw=hw)
    with single_thread():
        rgb, depth, _ = render_views(layout, viewmats, Ks, hw)
    images = (rgb * 255).round().permute(0, 3, 1, 2) / 255
    return layout, viewmats, Ks, images


def test_the_vggt_teacher_batches_clips_through_one_forward_and_converts_each():
    frame = vggt_frame((32, 48), "crop")
    clips, table = [], {}
    for seed in (1, 2):
        layout, viewmats, Ks, images = _clip(seed)
        outputs = perfect_vggt_outputs(layout, viewmats, Ks, frame, scale=0.5 + seed)
        table[preprocess_images(images, frame).numpy().tobytes()] = outputs
        clips.append((images, outputs))
    model = PerfectVGGT(table)
    teacher = VGGTTeacher(model=model, device="cpu", version="perfect+test")
    assert teacher.provenance()["geometry"].version == "perfect-test"  # '+' separates groups
    got = teacher.teach_batch([im for im, _ in clips], [{}, {}])
    assert model.calls == [((2, 2, 3, 350, 518), torch.float32)]
    for fields, (_, outputs) in zip(got, clips):
        expected = vggt_to_shard_fields(*outputs, frame)[0]
        for name in ("pose_enc", "points", "conf"):
            np.testing.assert_array_equal(fields[name], expected[name])
    np.testing.assert_array_equal(teacher(clips[1][0])["points"], got[1]["points"])


def test_the_vggt_teacher_refuses_a_batch_of_mixed_shapes():
    teacher = VGGTTeacher(model=PerfectVGGT({}), device="cpu", version="t")
    with pytest.raises(ValueError, match="one shape"):
        teacher.teach_batch([torch.zeros(2, 3, 32, 48), torch.zeros(3, 3, 32, 48)], [{}, {}])


def test_weights_load_without_running_code(tmp_path, capsys):
    state = {"a.weight": torch.arange(6.0).reshape(2, 3), "b.bias": torch.ones(2)}
    torch.save(state, tmp_path / "plain.pt")
    torch.save({"model": state, "epoch": 3}, tmp_path / "training.pt")
    from safetensors.torch import save_file

    save_file(state, str(tmp_path / "model.safetensors"))
    for name in ("plain.pt", "training.pt", "model.safetensors"):
        loaded = load_state_dict(tmp_path / name)
        assert set(loaded) == set(state) and torch.equal(loaded["a.weight"], state["a.weight"])

    class Payload:
        def __reduce__(self):
            return (print, ("this must never run",))

    (tmp_path / "evil.pt").write_bytes(pickle.dumps({"x": Payload()}))
    with pytest.raises(UnsafeFileError, match=r"evil\.pt"):
        load_state_dict(tmp_path / "evil.pt")
    assert "must never run" not in capsys.readouterr().out
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match=r"list\.pt: expected a state dict"):
        load_state_dict(tmp_path / "list.pt")
    with pytest.raises(FileNotFoundError, match="--weights"):
        load_state_dict(tmp_path / "missing.pt")


def test_vggt_needs_weights_and_an_injected_model_needs_a_version():
    with pytest.raises(ValueError, match="needs --weights"):
        VGGTTeacher(weights=None, device="cpu")
    with pytest.raises(ValueError, match="version"):
        VGGTTeacher(model=torch.nn.Identity(), device="cpu")
    with pytest.raises(ValueError, match="mode must be one of"):
        VGGTTeacher(model=torch.nn.Identity(), device="cpu", version="v", mode="squash")


@pytest.mark.skipif(HAS_VGGT, reason="the vggt package is installed here")
def test_without_the_package_the_error_says_how_to_install_it(tmp_path):
    torch.save({"w": torch.zeros(1)}, tmp_path / "w.pt")
    with pytest.raises(ImportError, match="not on the package index.*pip install -e"):
        TEACHERS.build("vggt", weights=str(tmp_path / "w.pt"), device="cpu")
    assert "facebookresearch/vggt" in VGGT_HINT


@pytest.mark.slow
@pytest.mark.skipif(not HAS_VGGT, reason="the official vggt package is not installed (not on the package index)")
def test_the_official_model_runs_from_a_local_state_dict(tmp_path):
    from vggt.models.vggt import VGGT

    torch.manual_seed(0)
    torch.save(VGGT().state_dict(), tmp_path / "vggt_random.pt")  # random weights: only the code path is checked
    teacher = VGGTTeacher(weights=str(tmp_path / "vggt_random.pt"), device="auto")
    _, _, _, images = _clip(5, hw=(28, 42))
    fields = teacher(images)
    assert fields["pose_enc"].shape == (2, 9) and fields["points"].shape == (2, 28, 42, 3)
    assert fields["conf"].shape == (2, 28, 42) and (fields["conf"] >= 1).all()
    assert all(np.isfinite(v.astype(np.float64)).all() for v in fields.values())
    assert teacher.version.startswith("vggt-")
