"""JAX's persistent compilation cache: compile a program once per machine, not once per run.

``train.py``, ``eval.py`` and ``python -m endofast3r_jax.predict`` call :func:`enable` with
``config.compile_cache_dir`` before anything compiles. A later run of the same program with
the same shapes, flags and jax/jaxlib version loads the executable from the cache instead of
compiling it.
"""

from __future__ import annotations

import os

DEFAULT_DIR = '~/.cache/endofast3r_jax/jax'
# JAX caches only programs that took at least this long to compile (its default: 1 s); the
# demo's small eval and predict functions take less on a fast machine.
MIN_COMPILE_TIME_SECS = 0.1
# JAX's own setting; when it is set, it wins over the config (the test suite sets it).
ENV_VAR = 'JAX_COMPILATION_CACHE_DIR'


def enable(path: str) -> str | None:
  """Turns the cache on in ``path`` (``~`` expanded); returns the folder in use, or None.

  With ``JAX_COMPILATION_CACHE_DIR`` set, JAX has read it (and its own thresholds) itself, and
  ``path`` is ignored. Otherwise '' leaves the cache off. Call this before the first
  compilation: JAX decides once per process whether it uses the cache.
  """
  if os.environ.get(ENV_VAR):
    return os.environ[ENV_VAR]
  if not path:
    return None
  import jax  # pylint: disable=g-import-not-at-top  (entry points import this before JAX)
  folder = os.path.expanduser(path)
  jax.config.update('jax_compilation_cache_dir', folder)
  jax.config.update('jax_persistent_cache_min_compile_time_secs', MIN_COMPILE_TIME_SECS)
  return folder
