"""UniSplat: unified 3D representations from unposed multi-view images (CVPR 2026)."""

__version__ = "0.1.0"


def __getattr__(name: str):
    """``unisplat.load_model`` / ``unisplat.load_encoder`` without importing torch at ``import unisplat``."""
    if name == "load_model":
        from unisplat.reconstruction.model import load_model

        return load_model
    if name == "load_encoder":
        from unisplat.export.encoder import load_encoder

        return load_encoder
    raise AttributeError(f"module 'unisplat' has no attribute {name!r}")
