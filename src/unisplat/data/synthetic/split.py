"""Write synthetic shard sets: one per split, from disjoint seed streams, with evaluation indices.

Scene ``i`` of split ``s`` uses the seed tuple ``(seed, SPLIT_IDS[s], i)`` (numpy ``SeedSequence``
entropy), so train, val and test never share a scene and any scene can be regenerated alone.
Evaluation splits (val, test) also get ``evaluation_index.json``: context views spread over the
clip (its two ends by default), the others as targets, the measured context overlap and its tag.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import torch

from unisplat.data.synthetic.generate import GENERATOR_VERSION, resolve_text_encoder, generate_scene, single_thread
from unisplat.data.synthetic.overlap import context_overlap, context_views
from unisplat.overlap import overlap_tag
from unisplat.data.synthetic.scene import CLASSES

log = logging.getLogger(__name__)

SPLIT_IDS = {"train": 0, "val": 1, "test": 2}
EVALUATION_SPLITS = ("val", "test")
# The built-in set (every config's ``synthetic: {}``). 1,024 training clips were measured in issue 23 (session 11)
# and rejected: the demo's pose got worse (configs/pretrain/tiny.yaml's header has the numbers).
DEFAULT_SCENES_PER_SPLIT = {"train": 256, "val": 32, "test": 32}


def evaluation_entry(sample: dict, n_context: int = 2) -> dict | None:
    """NoPoSplat-style entry {"context", "target", "overlap", "tag"}; None when the overlap has no tag."""
    views = sample["meta"]["views"]
    context, target = context_views(views, n_context)
    with single_thread():
        overlap = context_overlap(
            torch.from_numpy(sample["depth"].astype("float32")),
            torch.from_numpy(sample["K"]),
            torch.from_numpy(sample["cams"]),
            context,
        )
    tag = overlap_tag(overlap)
    if tag is None:
        return None
    return {"context": context, "target": target, "overlap": round(overlap, 4), "tag": tag}


def write_synthetic_split(
    out_dir: str | os.PathLike,
    split: str,
    scenes: int,
    views: int = 4,
    res: int = 64,
    seed: int = 0,
    n_context: int = 2,
    text_encoder: str = "builtin",
    samples_per_shard: int = 256,
) -> Path:
    """Generate ``scenes`` clips of ``split`` into ``out_dir`` (shards + index.json [+ evaluation_index.json]).

    Args:
        out_dir: the split's shard-set folder.
        split: "train", "val" or "test" (selects the seed stream; val/test get an evaluation index).
        scenes: number of clips.
        views: views per clip (> n_context for evaluation splits, which need target views).
        res: image size (even).
        seed: base seed of the whole set.
        n_context: context views per evaluation entry.
        text_encoder: ``TEXT_ENCODERS`` name for the semantic teacher features.
        samples_per_shard: clips per tar.
    """
    from unisplat.data.shards import ShardWriter, write_evaluation_index

    if split not in SPLIT_IDS:
        raise ValueError(f"write_synthetic_split: split must be one of {list(SPLIT_IDS)}, got {split!r}")
    if scenes < 1:
        raise ValueError(f"write_synthetic_split: scenes must be >= 1, got {scenes}")
    evaluation = split in EVALUATION_SPLITS
    if evaluation and views <= n_context:
        raise ValueError(
            f"write_synthetic_split: {split} needs views > n_context ({n_context}) for target views, got {views}"
        )
    out_dir = Path(out_dir)
    encoder = resolve_text_encoder(text_encoder)
    from unisplat.text.record import encoder_record, index_fields

    meta = {"dataset": "synthetic", "seed": seed, "generator": GENERATOR_VERSION, "n_context": n_context,
            **index_fields(encoder_record(encoder))}
    entries: dict[str, dict | None] = {}
    with single_thread(), ShardWriter(out_dir, split, samples_per_shard, meta=meta, classes=CLASSES) as writer:
        for i in range(scenes):
            sample = generate_scene((seed, SPLIT_IDS[split], i), views, res, encoder, key=f"synth_{split}_{i:06d}")
            if evaluation:
                entries[sample["__key__"]] = evaluation_entry(sample, n_context)
            writer.write(sample)
        if evaluation:  # before the writer's index.json, whose presence marks the set complete
            write_evaluation_index(out_dir, entries)
    if evaluation:
        tags = [e["tag"] if e else None for e in entries.values()]
        log.info("%s: %d clips, overlap tags %s", split, scenes, {t: tags.count(t) for t in set(tags)})
    return out_dir


def ensure_synthetic(
    root: str | os.PathLike,
    scenes_per_split: dict[str, int] | None = None,
    views: int = 4,
    res: int = 64,
    seed: int = 0,
    text_encoder: str = "builtin",
) -> Path:
    """Generate every split of ``scenes_per_split`` (default :data:`DEFAULT_SCENES_PER_SPLIT`) under
    ``root/<split>`` unless it is there already (``index.json``, and ``evaluation_index.json`` for val/test).

    An existing split must match ``scenes``, ``views``, ``res``, ``seed`` and ``text_encoder``; a mismatch
    raises rather than silently using a different set.
    Returns ``root``.
    """
    scenes_per_split = scenes_per_split or DEFAULT_SCENES_PER_SPLIT
    root = Path(root)
    for split, scenes in scenes_per_split.items():
        folder = root / split
        index_path = folder / "index.json"
        has_eval = split not in EVALUATION_SPLITS or (folder / "evaluation_index.json").is_file()
        if index_path.is_file() and has_eval:
            index = json.loads(index_path.read_text())
            want = {"samples": scenes, "views": views, "height": res, "width": res, "seed": seed,
                    "text_encoder": text_encoder}
            got = {k: index.get(k) for k in want}
            if got != want:
                raise ValueError(f"ensure_synthetic: {index_path} holds {got}, asked for {want}; "
                                 f"delete {folder} to regenerate")
            continue
        log.info("generating synthetic %s split: %d scenes of %d views at %d px into %s", split, scenes, views,
                 res, folder)
        write_synthetic_split(folder, split, scenes, views, res, seed, text_encoder=text_encoder)
    return root
