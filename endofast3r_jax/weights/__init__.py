"""Checkpoint import: a restricted .pth reader and key maps from each checkpoint family."""

from endofast3r_jax.weights.errors import CheckpointError, UnsafeCheckpointError

__all__ = ['CheckpointError', 'UnsafeCheckpointError']
