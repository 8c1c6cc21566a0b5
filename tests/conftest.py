"""Shared test set-up: float32 matmuls at full precision everywhere (TF32 on GPUs would change
what the 1e-4 / 1e-5 tolerances mean) and a deterministic numpy RNG per test."""

import os

os.environ.setdefault('XLA_PYTHON_CLIENT_PREALLOCATE', 'false')

import jax
import numpy as np
import pytest

jax.config.update('jax_default_matmul_precision', 'highest')


@pytest.fixture
def rng() -> np.random.Generator:
  return np.random.default_rng(0)
