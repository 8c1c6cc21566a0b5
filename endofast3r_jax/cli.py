"""What the entry points share (``train.py``, ``eval.py``, ``python -m endofast3r_jax.predict``):
the ``--debug`` and ``--verbose`` flags, quiet logging, user errors without a traceback, and
the XLA:CPU default of :mod:`endofast3r_jax.xla_cpu`.

    cli.run(main)   # instead of absl's app.run(main)
"""

from __future__ import annotations

from collections.abc import Callable
import logging
import sys

from absl import app
from absl import flags

from endofast3r_jax import xla_cpu
from endofast3r_jax.errors import UserError

_DEBUG = flags.DEFINE_bool(
    'debug', False, 'Show the traceback of a user error (a missing file, a config that cannot '
    'run); without it the error is one message and exit status 1.')
_VERBOSE = flags.DEFINE_bool(
    'verbose', False, 'Also show orbax\'s INFO and WARNING lines (checkpoint manager options, '
    'restore throughput) and other libraries\' INFO lines (JAX\'s backend discovery).')

_PACKAGE_LOGGER = 'endofast3r_jax'


def configure_logging(verbose: bool) -> None:
  """This project's INFO logs on stderr; other libraries' INFO (JAX's backend discovery,
  orbax's) and orbax's WARNINGs only with ``verbose``.

  The 'jax' logger keeps its level: JAX reads it when imported, and a level set there makes
  JAX add a handler of its own, which prints every JAX warning twice.
  """
  logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                      format='%(asctime)s %(levelname)s %(message)s', stream=sys.stderr,
                      force=True)
  logging.getLogger(_PACKAGE_LOGGER).setLevel(logging.INFO)
  # Orbax logs through absl, INFO and WARNING alike, on every checkpoint manager it creates.
  logging.getLogger('absl').setLevel(logging.INFO if verbose else logging.ERROR)


def report_user_error(error: UserError) -> None:
  """The error as ``error: <line>`` lines on stderr."""
  for line in str(error).splitlines() or ['']:
    print(f'error: {line}', file=sys.stderr)


def run(main: Callable[[list[str]], None]) -> None:
  """``app.run(main)`` with :func:`xla_cpu.apply_defaults` first; a :class:`UserError` ends the
  program with its message and status 1 (its traceback too with ``--debug``)."""
  xla_cpu.apply_defaults()

  def guarded(argv: list[str]) -> None:
    configure_logging(_VERBOSE.value)
    try:
      main(argv)
    except UserError as e:
      if _DEBUG.value:
        raise
      report_user_error(e)
      sys.exit(1)

  app.run(guarded)
