"""UniSplat: unified 3D representations from unposed multi-view images (CVPR 2026)."""

__version__ = "0.1.0"


def __getattr__(name: str):
    """``unisplat.load_model`` without importing torch at ``import unisplat``."""
    if name == "load_model":
        from unisplat.reconstruction.model import load_model

        return load_model
    raise AttributeError(f"module 'unisplat' has no attribute {name!r}")
