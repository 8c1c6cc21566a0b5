"""Endo-FASt3r in JAX/Flax: self-supervised endoscopic depth and pose (MICCAI 2025)."""

__version__ = '0.1.0'
