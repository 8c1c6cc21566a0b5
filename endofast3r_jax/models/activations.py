"""The exact (erf) GELU of both ViTs, in the form torch computes it."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_SQRT_HALF = 0.7071067811865476  # a Python float: weakly typed, so bfloat16 stays bfloat16


def exact_gelu(x: jnp.ndarray) -> jnp.ndarray:
  """x·Φ(x) = x/2 · (1 + erf(x/√2)), as torch's ``nn.GELU()`` computes it.

  ``jax.nn.gelu(approximate=False)`` writes Φ through erfc, which XLA:CPU evaluates with an
  exponential and two rational approximations; erf is one. On a ViT-L MLP's [1600, 4096]
  activations the erf form is 2.7x faster, and as close to a float64 GELU as torch's own
  float32 one (docs/training.md, "Where a Reloc3rX pair's time goes").
  """
  return 0.5 * x * (1.0 + jax.lax.erf(x * _SQRT_HALF))
