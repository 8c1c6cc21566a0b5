"""PEFT adapters as drop-in replacements for a frozen ``nn.Dense`` (INTERFACE STUB: issue 5).

Contract used by the backbones (dinov2, croco):

    AdaptedDense(features, adapter=AdapterSpec(...) or None, name='query')(x, train=False)

- Without an adapter it is exactly ``nn.Dense(features)`` with params ``kernel`` (in, out) and
  ``bias`` (out,), so checkpoint import is a rename.
- With an adapter the frozen ``kernel``/``bias`` keep those names and every adapter parameter
  lives in a sub-dict ``adapter/`` so that one regex (``.*/adapter/.*``) selects them all.
- The MoRA branch uses dropout with the ``'dropout'`` RNG when ``train`` is True.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class AdapterSpec:
  """One adapted projection: its family and rank (hashable, so it can be a module field)."""
  kind: str  # lora | vector_lora | dora | mora | domora
  rank: int
  mora_rank: int
  mora_type: int = 6
  mora_dropout: float = 0.01
  dora_detach_norm: bool = False
  lora_alpha: float | None = None


class AdaptedDense(nn.Module):
  features: int
  adapter: AdapterSpec | None = None
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    if self.adapter is not None:
      raise NotImplementedError('adapters land with issue 5')
    return _dense(self, x)


def _dense(module: AdaptedDense, x: jnp.ndarray) -> jnp.ndarray:
  kernel = module.param('kernel', nn.initializers.lecun_normal(), (x.shape[-1], module.features))
  bias = module.param('bias', nn.initializers.zeros, (module.features,))
  dtype = module.dtype or x.dtype
  return jnp.dot(x.astype(dtype), kernel.astype(dtype)) + bias.astype(dtype)
