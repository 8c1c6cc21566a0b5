"""The train state: one plain pytree that orbax saves and restores whole."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

PyTree = Any


@flax.struct.dataclass
class TrainState:
  """Everything a step reads and writes.

  Attributes:
    step: optimisation steps taken (skipped ones included), int32 scalar.
    params: ``{'depth', 'pose', 'optical_flow', 'appearance_flow'}`` parameters, float32.
    batch_stats: BatchNorm running statistics of the flow networks.
    opt_state: ``{'flow': ..., 'main': ...}`` optax states of the two phases.
    rng: base PRNG key (uint32[2]); step ``s`` uses ``fold_in(rng, s)``, so it never changes.
    consecutive_skips: non-finite updates in a row up to now.
    total_skips: non-finite updates over the run.
  """
  step: jnp.ndarray
  params: PyTree
  batch_stats: PyTree
  opt_state: dict[str, optax.OptState]
  rng: jnp.ndarray
  consecutive_skips: jnp.ndarray
  total_skips: jnp.ndarray

  @property
  def variables(self) -> dict[str, PyTree]:
    """The model variables (``params`` and ``batch_stats``), as ``apply`` takes them."""
    return {'params': self.params, 'batch_stats': self.batch_stats}


def create(variables: dict[str, PyTree], txs: dict[str, optax.GradientTransformation],
           rng: jax.Array) -> TrainState:
  """A fresh state at step 0 from model variables and the per-phase optimizers."""
  params = variables['params']
  return TrainState(
      step=jnp.zeros((), jnp.int32),
      params=params,
      batch_stats=variables.get('batch_stats', {}),
      opt_state={name: tx.init(params) for name, tx in txs.items()},
      rng=jnp.asarray(rng, jnp.uint32),
      consecutive_skips=jnp.zeros((), jnp.int32),
      total_skips=jnp.zeros((), jnp.int32),
  )
