"""Shared test set-up: float32 everywhere, a deterministic numpy RNG per test, and the entry
points that tests run in subprocesses kept out of the user's compilation cache."""

import os

os.environ.setdefault('XLA_PYTHON_CLIENT_PREALLOCATE', 'false')

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
  return np.random.default_rng(0)


@pytest.fixture(autouse=True, scope='session')
def compile_cache_outside_home(tmp_path_factory):
  """train.py, eval.py and predict started by a test compile into a temporary cache, never the
  user's (``compile_cache.enable`` defers to JAX_COMPILATION_CACHE_DIR). JAX in this process
  read its environment when the test modules imported it, before this runs."""
  previous = os.environ.get('JAX_COMPILATION_CACHE_DIR')
  os.environ['JAX_COMPILATION_CACHE_DIR'] = str(tmp_path_factory.mktemp('jax_cache'))
  yield
  if previous is None:
    del os.environ['JAX_COMPILATION_CACHE_DIR']
  else:
    os.environ['JAX_COMPILATION_CACHE_DIR'] = previous
