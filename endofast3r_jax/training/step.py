"""The two-phase train step, written for one device, and its data-parallel jit wrapper.

On each batch (docs/objective.md): first the optical-flow phase updates the
flow networks, then the main phase, with the flow networks already updated and their new
BatchNorm statistics, updates the depth, pose and appearance-flow trainables.

Data parallelism is ``jax.jit`` over a 1-D ``data`` mesh of every device of every host: the
batch is sharded along its first axis, the state is replicated, and XLA inserts the gradient
all-reduce. Batch means inside the loss (BatchNorm statistics included) are therefore over the
global batch, so any device count gives the single-device losses. Nothing else in the package
knows how many devices there are.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import dataclasses
from typing import Any

import jax
from jax.sharding import NamedSharding, PartitionSpec as P
import jax.numpy as jnp
import numpy as np
import optax

from endofast3r_jax.data import pipeline
from endofast3r_jax.training import optim
from endofast3r_jax.training.state import TrainState

PyTree = Any
# (params, batch_stats, batch, rng) -> (loss, {'metrics', 'batch_stats', 'outputs'})
LossFn = Callable[[PyTree, PyTree, Mapping[str, jax.Array], jax.Array],
                  tuple[jax.Array, dict[str, Any]]]
StepFn = Callable[[TrainState, Mapping[str, jax.Array]],
                  tuple[TrainState, dict[str, jax.Array], dict[str, jax.Array]]]


@dataclasses.dataclass(frozen=True)
class Phase:
  """One phase of the step: its loss, its trainable mask (``partition.trainable_mask``) and
  the optimizer built on that mask; frozen leaves get neither a gradient nor an update."""
  name: str
  loss_fn: LossFn
  mask: PyTree
  tx: optax.GradientTransformation


def freeze(params: PyTree, mask: PyTree) -> PyTree:
  """``stop_gradient`` on the leaves where ``mask`` is False, so XLA drops their backward."""
  return jax.tree.map(lambda m, p: p if m else jax.lax.stop_gradient(p), mask, params)


def _trainable_leaves(tree: PyTree, mask: PyTree) -> list[jax.Array]:
  return [x for m, x in zip(jax.tree.leaves(mask), jax.tree.leaves(tree)) if m]


def _run_phase(phase: Phase, lr: jax.Array, params: PyTree, batch_stats: PyTree,
               opt_state: optax.OptState, batch: Mapping[str, jax.Array], rng: jax.Array):
  """One optimizer step; a non-finite loss or gradient leaves everything as it was."""

  def loss_of(p):
    return phase.loss_fn(freeze(p, phase.mask), batch_stats, batch, rng)

  (loss, aux), grads = jax.value_and_grad(loss_of, has_aux=True)(params)
  flat_grads = optim.flat(_trainable_leaves(grads, phase.mask))
  ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(flat_grads))

  def update():
    updates, new_opt_state = phase.tx.update(
        grads, optax.tree_utils.tree_set(opt_state, learning_rate=lr), params)
    return (optax.apply_updates(params, updates), aux.get('batch_stats', batch_stats),
            new_opt_state)

  # One conditional around the whole update: a jnp.where per leaf made XLA's CPU compile of the
  # demo step ~5 minutes instead of ~80 s, and the per-leaf optimizer work stays out of the
  # step's top-level program (docs/training.md, "Per-leaf work").
  params, batch_stats, opt_state = jax.lax.cond(
      ok, update, lambda: (params, batch_stats, opt_state))
  metrics = {f'{phase.name}/{k}': v for k, v in aux.get('metrics', {}).items()}
  metrics[f'{phase.name}/loss'] = loss
  metrics[f'{phase.name}/grad_norm'] = jnp.linalg.norm(flat_grads)
  return params, batch_stats, opt_state, ok, metrics, aux.get('outputs', {})


def make_train_step(phases: tuple[Phase, ...], schedule: optax.Schedule,
                    output_keys: tuple[str, ...] = ('disp0',)) -> StepFn:
  """The single-device step: ``(state, batch) -> (state, metrics, outputs)``.

  The phases run in order on the same batch; each sees the params and batch statistics left
  by the one before. ``outputs`` are the ``output_keys`` of the last phase's outputs (the
  others are dropped inside the compiled step, so they cost nothing).
  """

  def train_step(state: TrainState, batch: Mapping[str, jax.Array]):
    lr = jnp.asarray(schedule(state.step), jnp.float32)
    step_rng = jax.random.fold_in(state.rng, state.step)
    params, batch_stats = state.params, state.batch_stats
    opt_state = dict(state.opt_state)
    metrics, outputs, all_ok = {'lr': lr}, {}, jnp.array(True)
    for i, phase in enumerate(phases):
      params, batch_stats, opt_state[phase.name], ok, phase_metrics, outputs = _run_phase(
          phase, lr, params, batch_stats, opt_state[phase.name], batch,
          jax.random.fold_in(step_rng, i))
      metrics.update(phase_metrics)
      metrics[f'{phase.name}/skipped'] = (~ok).astype(jnp.int32)
      all_ok &= ok
    skipped = (~all_ok).astype(jnp.int32)
    consecutive = jnp.where(all_ok, 0, state.consecutive_skips + 1).astype(jnp.int32)
    new_state = state.replace(
        step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state,
        consecutive_skips=consecutive, total_skips=state.total_skips + skipped)
    metrics.update(skipped=skipped, consecutive_skips=consecutive,
                   total_skips=new_state.total_skips)
    return new_state, metrics, {k: v for k, v in outputs.items() if k in output_keys}

  return train_step


def _device_dtype(dtype: np.dtype) -> np.dtype:
  """A host array's dtype on the device: int64 (e.g. sample indices) as int32, as JAX runs
  without x64."""
  return np.dtype(np.int32) if dtype == np.int64 else np.dtype(dtype)


def _global_shape(local: np.ndarray) -> tuple[int, ...]:
  """The global batch's shape of one process's slice (equal slices on every process)."""
  return (local.shape[0] * jax.process_count(),) + local.shape[1:]


@dataclasses.dataclass(frozen=True)
class DataParallel:
  """A 1-D ``data`` mesh over all devices (all hosts): batch sharded on axis 0, state replicated."""
  mesh: jax.sharding.Mesh

  @classmethod
  def create(cls, devices: list[jax.Device] | None = None) -> 'DataParallel':
    devices = jax.devices() if devices is None else devices
    mesh = jax.sharding.Mesh(np.asarray(devices), ('data',))
    return cls(mesh)

  @property
  def num_devices(self) -> int:
    return self.mesh.size

  @property
  def replicated(self) -> NamedSharding:
    return NamedSharding(self.mesh, P())

  @property
  def batch_sharding(self) -> NamedSharding:
    return NamedSharding(self.mesh, P('data'))

  def check_batch_size(self, global_batch: int) -> None:
    pipeline.check_batch_splits(global_batch, self.num_devices, 'devices of the data mesh')

  def replicate(self, tree: PyTree) -> PyTree:
    """Places host or device values replicated on every device (same value on every host)."""
    return jax.device_put(tree, self.replicated)

  def abstract(self, tree: PyTree) -> PyTree:
    """ShapeDtypeStructs of ``tree``'s leaves (weak types kept) with the replicated sharding:
    a restore target for any device count, and what a state placed by :meth:`replicate` or
    ``jit(out_shardings=replicated)`` is compiled for."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(
        x.shape, x.dtype, sharding=self.replicated, weak_type=x.weak_type), tree)

  def shard_batch(self, local_batch: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
    """This host's slice of the global batch → global arrays sharded along the batch axis."""
    def put(x):
      x = np.asarray(x)
      x = x.astype(_device_dtype(x.dtype), copy=False)
      return jax.make_array_from_process_local_data(self.batch_sharding, x, _global_shape(x))
    return {k: put(v) for k, v in local_batch.items()}

  def batch_spec(self, local_batch: Mapping[str, np.ndarray]) -> dict[str, jax.ShapeDtypeStruct]:
    """What :meth:`shard_batch` makes of ``local_batch``, as ShapeDtypeStructs."""
    def spec(x):
      x = np.asarray(x)
      return jax.ShapeDtypeStruct(_global_shape(x), _device_dtype(x.dtype),
                                  sharding=self.batch_sharding)
    return {k: spec(v) for k, v in local_batch.items()}

  def jit_step(self, train_step: StepFn) -> Callable:
    """The step compiled once: the state buffers are donated and come back replicated."""
    return jax.jit(train_step, in_shardings=(self.replicated, self.batch_sharding),
                   out_shardings=(self.replicated, self.replicated, self.replicated),
                   donate_argnums=(0,))
