"""The one error type of the data side: every message names the file and, where there is one,
the split line that asked for it."""

from endofast3r_jax.errors import UserError


class DataError(UserError):
  """A split line, image, depth map or pose file is missing, malformed or of the wrong size."""
