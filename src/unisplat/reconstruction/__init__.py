"""Reconstruction from a person's own photos (``unisplat reconstruct``, ``unisplat.load_model``) and over shard
sets (``unisplat predict``): image preparation, the :class:`Reconstruction` result and its standard files."""
