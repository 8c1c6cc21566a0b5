"""Orbax checkpoints of a run: periodic, the best by validation metric, keep-N, asynchronous.

Layout under ``<workdir>/checkpoints/<step>/`` (orbax writes a tmp dir and commits it
atomically, so a run killed mid-save leaves the previous checkpoints intact):

- ``params``: ``{'params', 'batch_stats'}``, the model variables: all that evaluation and export
  need (:func:`restore_params`);
- ``train``: the rest of the train state (both optimizer states, step, RNG key, skip counters);
- ``data``: the data position (JSON: step, epoch, steps per epoch, global batch);
- ``config``: the run's config (JSON).

The params are stored once, in ``params``; a full restore reads both items. Kept: the latest
``checkpoint.keep`` checkpoints plus the best one by ``checkpoint.best_metric`` (orbax's record).
Restores take an abstract target with shardings, so they land on any device count.
"""

from __future__ import annotations

from collections.abc import Mapping
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from endofast3r_jax.training.state import TrainState

PyTree = Any
CHECKPOINT_SUBDIR = 'checkpoints'
# Validation metrics where larger is better (depth accuracy thresholds); all others: smaller.
HIGHER_IS_BETTER = frozenset({'a1', 'a2', 'a3', 'delta1', 'delta2', 'delta3'})
_TREE_ITEMS = ('params', 'train')
_JSON_ITEMS = ('data', 'config')


def _registry() -> ocp.handlers.DefaultCheckpointHandlerRegistry:
  registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
  for name in _TREE_ITEMS:
    registry.add(name, ocp.args.StandardSave)
    registry.add(name, ocp.args.StandardRestore)
  for name in _JSON_ITEMS:
    registry.add(name, ocp.args.JsonSave)
    registry.add(name, ocp.args.JsonRestore)
  return registry


def _metric_fn(best_metric: str):
  return lambda metrics: float(metrics[best_metric])


def _best_mode(best_metric: str) -> str:
  return 'max' if best_metric in HIGHER_IS_BETTER else 'min'


def _best_options(best_metric: str) -> dict[str, Any]:
  return {'best_fn': _metric_fn(best_metric), 'best_mode': _best_mode(best_metric)}


def checkpoint_dir(path: str) -> str:
  """The manager directory for a workdir or for a checkpoint directory itself."""
  path = os.path.abspath(path)
  sub = os.path.join(path, CHECKPOINT_SUBDIR)
  return sub if os.path.isdir(sub) or not os.path.isdir(path) else path


def _split(state: TrainState) -> tuple[PyTree, PyTree]:
  variables = {'params': state.params, 'batch_stats': state.batch_stats}
  train = {'step': state.step, 'opt_state': state.opt_state, 'rng': state.rng,
           'consecutive_skips': state.consecutive_skips, 'total_skips': state.total_skips}
  return variables, train


class Checkpointer:
  """The run's ``CheckpointManager`` with its save and keep policy (process-safe, not threads)."""

  def __init__(self, workdir: str, *, keep: int, best_metric: str, async_save: bool = True):
    self.best_metric = best_metric
    policy = ocp.checkpoint_managers
    preservation = policy.AnyPreservationPolicy([
        policy.LatestN(keep),
        policy.BestN(get_metric_fn=_metric_fn(best_metric),
                     reverse=_best_mode(best_metric) == 'min', n=1,
                     keep_checkpoints_without_metrics=False),
    ])
    options = ocp.CheckpointManagerOptions(
        save_interval_steps=1, preservation_policy=preservation,
        enable_async_checkpointing=async_save, cleanup_tmp_directories=True,
        **_best_options(best_metric))
    self.directory = os.path.join(os.path.abspath(workdir), CHECKPOINT_SUBDIR)
    self.manager = ocp.CheckpointManager(self.directory, options=options,
                                         handler_registry=_registry())

  @classmethod
  def from_config(cls, workdir: str, ckpt_cfg) -> 'Checkpointer':
    return cls(workdir, keep=ckpt_cfg.keep, best_metric=ckpt_cfg.best_metric,
               async_save=ckpt_cfg.async_save)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def best(self) -> tuple[int | None, float | None]:
    """The best step by ``best_metric`` and its value, once the pending saves are written."""
    self.manager.wait_until_finished()
    step = self.manager.best_step()
    if step is None:
      return None, None
    return step, _metric_fn(self.best_metric)(self.manager.metrics(step))

  def save(self, state: TrainState, *, data_position: Mapping[str, Any],
           config_json: Mapping[str, Any], metrics: Mapping[str, float] | None = None) -> None:
    """Starts an (asynchronous) save of ``state`` at its step; ``metrics`` rank it for 'best'."""
    step = int(jax.device_get(state.step))
    variables, train = _split(state)
    if metrics is not None:
      metrics = {k: float(v) for k, v in metrics.items()}
    self.manager.save(step, args=ocp.args.Composite(
        params=ocp.args.StandardSave(variables), train=ocp.args.StandardSave(train),
        data=ocp.args.JsonSave(dict(data_position)), config=ocp.args.JsonSave(dict(config_json))),
        metrics=metrics, force=True)

  def restore(self, abstract_state: TrainState,
              step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
    """The state and data position at ``step`` (default: latest) onto ``abstract_state``'s shardings."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f'no checkpoint to resume from in {self.directory}')
    variables, train = _split(abstract_state)
    restored = self.manager.restore(step, args=ocp.args.Composite(
        params=ocp.args.StandardRestore(variables), train=ocp.args.StandardRestore(train),
        data=ocp.args.JsonRestore()))
    v, t = restored['params'], restored['train']
    state = abstract_state.replace(params=v['params'], batch_stats=v['batch_stats'], **t)
    return state, dict(restored['data'])

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()


def _read_only_manager(directory: str, best_metric: str | None = None) -> ocp.CheckpointManager:
  best = _best_options(best_metric) if best_metric else {}
  return ocp.CheckpointManager(
      directory, options=ocp.CheckpointManagerOptions(read_only=True, **best),
      handler_registry=_registry())


def restore_config(path: str, step: int | None = None) -> dict[str, Any]:
  """The config JSON saved with a checkpoint (``path``: workdir or checkpoint directory)."""
  directory = checkpoint_dir(path)
  manager = _read_only_manager(directory)
  step = _resolve_step(manager, directory, step)
  return dict(manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))['config'])


def _resolve_step(manager: ocp.CheckpointManager, directory: str, step: int | str | None) -> int:
  if step == 'best':
    best_metric = restore_config(directory)['checkpoint']['best_metric']
    step = _read_only_manager(directory, best_metric).best_step()
  elif step is None:
    step = manager.latest_step()
  if step is None:
    raise FileNotFoundError(f'no checkpoint found in {directory}')
  if step not in manager.all_steps():
    raise FileNotFoundError(f'no checkpoint at step {step} in {directory}; '
                            f'available: {sorted(manager.all_steps())}')
  return int(step)


def restore_params(path: str, step: int | str | None = None,
                   sharding: jax.sharding.Sharding | None = None) -> dict[str, PyTree]:
  """The model variables ``{'params', 'batch_stats'}`` of a checkpoint, for eval and export.

  Args:
    path: a run's workdir or its ``checkpoints`` directory.
    step: a step number, None for the latest, or ``'best'`` for the best by validation metric.
    sharding: where the arrays land (default: the first local device), whatever the device
      count the checkpoint was written with.
  """
  directory = checkpoint_dir(path)
  if not os.path.isdir(directory):
    raise FileNotFoundError(f'no checkpoint directory at {path}')
  manager = _read_only_manager(directory)
  step = _resolve_step(manager, directory, step)
  sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  metadata = manager.item_metadata(step)['params']
  tree = getattr(metadata, 'tree', metadata)
  abstract = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding),
                          tree)
  restored = manager.restore(step, args=ocp.args.Composite(
      params=ocp.args.StandardRestore(abstract)))
  return dict(restored['params'])
