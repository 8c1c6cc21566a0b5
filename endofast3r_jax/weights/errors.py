"""Errors raised while reading or matching checkpoints. Each message names the file and key."""

from endofast3r_jax.errors import UserError


class CheckpointError(UserError):
  """A checkpoint cannot be read, or does not match the model it is loaded into."""


class UnsafeCheckpointError(CheckpointError):
  """A pickle names a global outside the allow-list: it was refused before running."""
