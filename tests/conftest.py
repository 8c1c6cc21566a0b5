"""Shared test set-up: float32 matmuls at full precision everywhere (TF32 on GPUs would change
what the 1e-4 / 1e-5 tolerances mean), a deterministic numpy RNG per test, and the environment
of the training subprocesses."""

import os

os.environ.setdefault('XLA_PYTHON_CLIENT_PREALLOCATE', 'false')

import jax
import numpy as np
import pytest

jax.config.update('jax_default_matmul_precision', 'highest')


@pytest.fixture
def rng() -> np.random.Generator:
  return np.random.default_rng(0)


@pytest.fixture(scope='module')
def subprocess_env(tmp_path_factory) -> dict[str, str]:
  """The environment of a test's training subprocesses: CPU, the default device count, and a
  persistent compilation cache of the module's own (so its later runs do not compile again)."""
  e = dict(os.environ)
  e.update(JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp('jax_cache')),
           JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS='0',
           JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES='0',
           JAX_DISABLE_MOST_OPTIMIZATIONS='1', JAX_PLATFORMS='cpu')
  e.pop('XLA_FLAGS', None)
  return e
