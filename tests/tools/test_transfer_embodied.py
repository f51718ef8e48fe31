"""tools/bench/transfer_embodied.py: its trivial baselines score the scenes the models are scored on."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from unisplat.data.shards import index_urls, iter_shard, read_evaluation_index, write_evaluation_index
from unisplat.data.synthetic import write_synthetic_split

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("transfer_embodied", ROOT / "tools" / "bench" / "transfer_embodied.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_baselines_skip_the_scenes_the_index_sampler_skips(tmp_path):
    """A null entry of evaluation_index.json is not scored by the occupancy / grounding configs: nor by the
    baselines next to them."""
    test = write_synthetic_split(tmp_path / "synth" / "test", "test", scenes=3, views=3, res=16)
    entries = read_evaluation_index(test)
    skipped = sorted(entries)[1]
    write_evaluation_index(test, {**entries, skipped: None})
    module = _module()
    scored = [s["__key__"] for s in module._scenes(tmp_path / "synth", "test", scored=True)]
    assert scored == [k for k in sorted(entries) if k != skipped]
    prompts = {s["__key__"]: len(s.get("refer", [])) for url in index_urls(test) for s in iter_shard(url)}
    assert prompts[skipped] > 0  # the skipped scene has prompts, so counting it would change the baseline
    assert module.grounding_baselines(tmp_path / "synth")["_prompts"] == sum(prompts[k] for k in scored)
