"""The `unisplat` command: quick help, registered components, data commands, fit end to end."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from unisplat.cli import list_components, main


def test_help_answers_quickly_without_heavy_imports():
    start = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", "import sys; from unisplat.cli import main; main(['--help']); "
         "print('torch' in sys.modules, 'lightning' in sys.modules)"],
        capture_output=True, text=True, check=True,
    ).stdout
    assert "fit" in out and "data synth" in out and "list" in out
    assert out.strip().endswith("False False"), "--help must not import torch or lightning"
    assert time.perf_counter() - start < 10


def test_list_names_every_registry_and_core_component():
    text = list_components()
    for name in ("encoders", "decoders", "heads", "renderers", "text_encoders", "vit_tiny_test", "vit_large",
                 "multiview", "gaussian_coarse", "camera", "torch", "builtin", "teachers", "oracle", "vggt"):
        assert name in text, name


def test_unknown_command_exits_with_usage(capsys):
    with pytest.raises(SystemExit) as err:
        main(["frobnicate"])
    assert err.value.code == 2 and "unknown command" in capsys.readouterr().err


def test_data_synth_then_inspect(tmp_path, capsys):
    main(["data", "synth", "--out", str(tmp_path), "--scenes", "3", "--eval-scenes", "2", "--res", "32",
          "--splits", "train", "test"])
    assert (tmp_path / "train" / "index.json").is_file() and (tmp_path / "test" / "evaluation_index.json").is_file()
    main(["data", "inspect", str(tmp_path / "train"), "--rerun", str(tmp_path / "train.rrd")])
    out = capsys.readouterr().out
    assert "3 valid" in out and (tmp_path / "train.rrd").is_file()


def test_data_synth_defaults_are_the_built_in_set(tmp_path):
    """Without --scenes / --eval-scenes the CLI writes the sizes every config's ``synthetic: {}`` asks for, so the
    set it makes is the one ``unisplat fit`` finds in place (a size mismatch would make ensure_synthetic raise)."""
    import json

    from unisplat.data.synthetic import DEFAULT_SCENES_PER_SPLIT, ensure_synthetic

    main(["data", "synth", "--out", str(tmp_path), "--res", "16", "--views", "3", "--splits", "val"])
    index = json.loads((tmp_path / "val" / "index.json").read_text())
    assert index["samples"] == DEFAULT_SCENES_PER_SPLIT["val"] == 32
    ensure_synthetic(tmp_path, {"val": DEFAULT_SCENES_PER_SPLIT["val"]}, views=3, res=16)  # found in place
    with pytest.raises(SystemExit):
        main(["data", "synth", "--out", str(tmp_path), "--splits", "valid"])
