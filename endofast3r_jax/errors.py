"""The base of every user error: a missing file, a malformed input, a config that cannot run.

The entry points (``train.py``, ``eval.py``, ``python -m endofast3r_jax.predict``) print a
:class:`UserError` as one message and exit with status 1; ``--debug`` shows its traceback.
"""


class UserError(ValueError):
  """Something the user can fix: the message says what and where."""


class ConfigError(UserError):
  """A config field or flag names something missing, or asks for something that cannot run."""
