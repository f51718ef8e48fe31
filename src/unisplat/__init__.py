"""UniSplat: unified 3D representations from unposed multi-view images (CVPR 2026)."""

__version__ = "0.1.0"
