"""Errors raised while reading or matching checkpoints. Each message names the file and key."""


class CheckpointError(ValueError):
  """A checkpoint cannot be read, or does not match the model it is loaded into."""


class UnsafeCheckpointError(CheckpointError):
  """A pickle names a global outside the allow-list: it was refused before running."""
