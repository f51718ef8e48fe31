"""The built-in synthetic dataset (DESIGN §4.2): procedural textured rooms, ray cast exactly.

``generate_scene`` makes one clip as a sample dict; ``write_synthetic_split`` writes a split's shards
(plus ``evaluation_index.json`` for val/test); ``ensure_synthetic`` generates missing splits.
"""

from unisplat.data.synthetic.generate import GENERATOR_VERSION, generate_scene
from unisplat.data.synthetic.overlap import context_overlap, context_views
from unisplat.overlap import overlap_tag
from unisplat.data.synthetic.scene import CLASSES
from unisplat.data.synthetic.split import (
    DEFAULT_SCENES_PER_SPLIT, SPLIT_IDS, ensure_synthetic, evaluation_entry, write_synthetic_split,
)

__all__ = [
    "CLASSES",
    "DEFAULT_SCENES_PER_SPLIT",
    "GENERATOR_VERSION",
    "SPLIT_IDS",
    "context_overlap",
    "context_views",
    "ensure_synthetic",
    "evaluation_entry",
    "generate_scene",
    "overlap_tag",
    "write_synthetic_split",
]
