"""Shared by the tests of tools/bench/: the scripts are tools, not part of the package, so a test loads one as a
module from its file."""

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

BENCH = Path(__file__).resolve().parents[2] / "tools" / "bench"


def load_tool(name: str) -> ModuleType:
    """tools/bench/<name>.py as a module."""
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def tool_loader():
    return load_tool


@pytest.fixture(scope="session")
def synth_2x2(tmp_path_factory) -> Path:
    """A tiny synthetic set (2 train and 2 val scenes, 3 views, 32²) for the ceiling tools; read-only."""
    from unisplat.data.synthetic import ensure_synthetic

    return ensure_synthetic(tmp_path_factory.mktemp("tools_synth") / "synth", {"train": 2, "val": 2}, views=3, res=32)
