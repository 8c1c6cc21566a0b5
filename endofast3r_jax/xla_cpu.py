"""The CPU settings of the entry points: convolutions through Eigen, and the malloc in use.

jaxlib 0.10 hands both dots and convolutions to YNNPACK by default. YNNPACK's dots are the
fastest this jaxlib has, but its convolutions are several times slower than Eigen's on the
shapes these networks use, the gradients most of all (docs/training.md, "CPU kernel
libraries"). ``train.py``, ``eval.py`` and ``python -m endofast3r_jax.predict`` therefore
remove YNNPACK's convolution fusion (``cli.run`` calls :func:`apply_defaults`); the dots stay
with YNNPACK. GPU and TPU ignore the flag.

A user's own ``XLA_FLAGS`` that sets ``--xla_cpu_experimental_ynn_fusion_type`` wins; for
jaxlib's default, pass
``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=individual_dot,individual_convolution``.

XLA:CPU allocates its temporaries at every execution and frees them after; glibc's malloc
hands large blocks back to the kernel, which faults them in again at the next use. A caching
malloc preloaded into the process (``LD_PRELOAD``) keeps them: :func:`malloc_library` names
the one in use, which ``train.py`` logs on CPU (docs/training.md, "The malloc on CPU").
"""

from __future__ import annotations

from collections.abc import MutableMapping
import os
import re

FUSION_TYPE_FLAG = 'xla_cpu_experimental_ynn_fusion_type'
CONVOLUTIONS_THROUGH_EIGEN = f'--{FUSION_TYPE_FLAG}=-individual_convolution'


def add_flag(flag: str, environ: MutableMapping[str, str] = os.environ) -> str:
  """Adds ``flag`` (``--name=value``) to ``XLA_FLAGS`` unless that names ``name`` already;
  returns the resulting ``XLA_FLAGS``.

  XLA reads the variable when JAX creates its CPU client, so call this before the first
  computation (importing JAX is fine).
  """
  flags = environ.get('XLA_FLAGS', '')
  if flag.lstrip('-').split('=', 1)[0] not in flags:
    flags = f'{flags} {flag}'.strip()
    environ['XLA_FLAGS'] = flags
  return flags


def apply_defaults(environ: MutableMapping[str, str] = os.environ) -> str:
  """:func:`add_flag` of :data:`CONVOLUTIONS_THROUGH_EIGEN`, unless ``XLA_FLAGS`` sets the
  YNNPACK fusions itself."""
  return add_flag(CONVOLUTIONS_THROUGH_EIGEN, environ)


CACHING_MALLOCS = ('tcmalloc', 'jemalloc')


def malloc_library(maps: str = '/proc/self/maps') -> str:
  """``'tcmalloc'`` or ``'jemalloc'`` where the process maps that library (preloaded, as
  ``LD_PRELOAD=libtcmalloc_minimal.so.4``), else ``'system'``; ``'unknown'`` without ``maps``
  (not Linux)."""
  try:
    with open(maps) as f:
      libraries = {line.rsplit('/', 1)[-1].strip() for line in f if '/' in line}
  except OSError:
    return 'unknown'
  for name in CACHING_MALLOCS:
    if any(re.match(rf'lib{name}(_minimal)?\.so', lib) for lib in libraries):
      return name
  return 'system'
