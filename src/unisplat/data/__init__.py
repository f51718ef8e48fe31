"""Data: the shard schema, shard reading/writing, view sampling and the streaming DataModule (DESIGN §4).

Submodules import what they need; this package imports nothing heavy, so ``unisplat --help`` stays fast.
Entry points: :mod:`unisplat.data.schema` (``CLASSES``, ``validate_sample``, ``SampleError``),
:mod:`unisplat.data.shards` (``ShardWriter``, ``write_evaluation_index``, ``iter_shard``, ``rewrite_shard``,
``update_index``, ``iter_samples``, ``read_index``: shard sets written with ``webdataset.TarWriter`` and
read through webdataset's pipeline stages),
:mod:`unisplat.data.views` (view samplers, crops that keep intrinsics right, ``collate_clips``),
:mod:`unisplat.data.datamodule` (``MultiViewDataModule``) and :mod:`unisplat.data.synthetic`.
"""
