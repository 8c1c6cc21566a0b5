"""``train_and_evaluate``: the whole run, from initialisation or a checkpoint to the summary.

Sections, in order: devices → task and state (restore) → step and state (the step compiles on
a thread while a fresh run initialises and loads its checkpoints) → writers, data → loop
(step, logging, images, validation every epoch, checkpoints) → summary. The host side of the
finished steps (skip guard, logging window, validations) is one ``_Reporter``; the best step is
orbax's record (``Checkpointer.best``).

Resume order: the latest checkpoint in ``<workdir>/checkpoints`` if there is one (or an error
with ``resume=True`` if there is none), else a fresh initialisation from the config's
pretrained checkpoints. The data position is the step: ``train_batches(start_step=step)``
replays the same batches, and step ``s`` draws its randomness from ``fold_in(rng, s)``, so a
resumed run is bitwise the uninterrupted one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import os
import threading
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm.contrib import logging as tqdm_logging

from endofast3r_jax import xla_cpu
from endofast3r_jax.evaluation import depth_metrics
from endofast3r_jax.training import checkpoint as ckpt_lib
from endofast3r_jax.training import metrics_writer
from endofast3r_jax.training import optim
from endofast3r_jax.training import partition
from endofast3r_jax.training import progress
from endofast3r_jax.training import state as state_lib
from endofast3r_jax.training import step as step_lib

CALIBRATION_FRAMES = 16  # training frames that model.depth.calibrate_head fits the head on
POSE_CALIBRATION_SAMPLES = 32  # training samples whose pairs model.pose.calibrate_head fits on

PyTree = Any
log = logging.getLogger(__name__)


class TrainingDivergedError(RuntimeError):
  """Raised after ``optim.max_consecutive_skips`` non-finite updates in a row."""


@dataclasses.dataclass(frozen=True)
class Task:
  """What the loop trains; every piece is a pure function (tests pass a toy one).

  Attributes:
    init_variables: rng → ``{'params', 'batch_stats'}`` (traced under ``jax.jit``).
    load_pretrained: host-side fill of fresh variables from pretrained checkpoints.
    flow_loss, main_loss: ``(params, batch_stats, batch, rng) -> (loss, aux)``.
    predict_depth: ``(variables, images01 [B,H,W,3]) -> disp [B,H,W,1]`` in (0, 1), or None.
    train_batches: ``(start_step, process_index, process_count) -> iterator`` of host batches.
    eval_batches: ``() -> iterable`` of validation batches with ``depth_gt``, or None.
    steps_per_epoch: optimisation steps per epoch.
    patterns: ``{'flow': regexes, 'main': regexes}`` of the trainable leaves of each phase.
    holds: per phase, ``(regexes, steps)``: those leaves get a zero update for the phase's
      first ``steps`` optimizer updates (``optim.hold_steps``).
    overwritten: whether ``load_pretrained`` replaces the leaf at a '/'-joined path
      ('params/pose/dec_norm/scale') whatever its init; a fresh run does not compute the random
      init of those leaves.
  """
  init_variables: Callable[[jax.Array], dict[str, PyTree]]
  load_pretrained: Callable[[dict[str, PyTree]], dict[str, PyTree]]
  flow_loss: step_lib.LossFn
  main_loss: step_lib.LossFn
  predict_depth: Callable[[dict[str, PyTree], jax.Array], jax.Array] | None
  train_batches: Callable[[int, int, int], Iterator[dict[str, np.ndarray]]]
  eval_batches: Callable[[], Iterable[dict[str, np.ndarray]]] | None
  steps_per_epoch: int
  patterns: dict[str, tuple[str, ...]]
  holds: dict[str, tuple[tuple[tuple[str, ...], int], ...]] = dataclasses.field(
      default_factory=dict)
  overwritten: Callable[[str], bool] = lambda path: False


def _calibration_pairs(batches: list[dict[str, np.ndarray]], frame_ids: tuple[int, ...],
                       pose_input_order: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(view 1, view 2 [P, H, W, 3], K [P, 3, 3]) of every (source, target) pair of ``batches``,
  the pairs and the order in which the objective feeds them to the pose network."""
  from endofast3r_jax import objective  # pylint: disable=g-import-not-at-top
  first, second, K = [], [], []
  for batch in batches:
    frames = batch['frames']
    batch_size, sources = frames.shape[0], frames.shape[1] - 1
    view1, view2 = objective.pose_pairs(
        sources, batch_size, objective.later_sources(pose_input_order, frame_ids, sources))
    merged = np.swapaxes(frames, 0, 1).reshape((-1,) + frames.shape[2:])  # frame-major
    first.append(merged[view1])
    second.append(merged[view2])
    K.append(np.tile(batch['K'], (sources, 1, 1)))
  return np.concatenate(first), np.concatenate(second), np.concatenate(K)


def endofast3r_task(config: ml_collections.ConfigDict) -> Task:
  """The real task: Endo-FASt3r's model, objective and data pipeline from ``config``."""
  # pylint: disable=g-import-not-at-top
  from endofast3r_jax import objective
  from endofast3r_jax import pretrained
  from endofast3r_jax.data import pipeline
  from endofast3r_jax.models import endofast3r
  # pylint: enable=g-import-not-at-top
  model = endofast3r.build_model(config)
  loss_options = objective.LossOptions(**config.loss)
  steps_per_epoch = config.optim.steps_per_epoch or pipeline.steps_per_epoch(config)

  def train_batches(start_step, process_index, process_count):
    return pipeline.train_batches(config, start_step=start_step, process_index=process_index,
                                  process_count=process_count)

  def eval_batches():
    return pipeline.eval_batches(config, config.data.val_split, config.eval.batch_size)

  def load_pretrained(variables):
    variables = pretrained.load_pretrained(variables, config.model, config.init_from)
    calibrate_depth, calibrate_pose = (config.model.depth.calibrate_head,
                                       config.model.pose.calibrate_head)
    if not (calibrate_depth or calibrate_pose):
      return variables
    # The same frames on every process: the first batches of process 0's stream.
    samples = max(CALIBRATION_FRAMES if calibrate_depth else 0,
                  POSE_CALIBRATION_SAMPLES if calibrate_pose else 0)
    batches = list(pipeline.train_batches(
        config, start_step=0, process_index=0, process_count=1,
        num_steps=-(-samples // config.optim.batch_size)))
    if calibrate_depth:
      frames = np.concatenate([batch['frames'][:, 0] for batch in batches])[:CALIBRATION_FRAMES]
      variables = pretrained.calibrate_depth_head(variables, model, frames)
    if calibrate_pose:
      first, second, K = _calibration_pairs(batches, tuple(config.data.frame_ids),
                                            config.loss.pose_input_order)
      variables = pretrained.calibrate_pose_head(variables, model, config.model.pose, first,
                                                 second, K)
    return variables

  return Task(
      init_variables=lambda rng: endofast3r.init_variables(model, rng, config),
      load_pretrained=load_pretrained,
      flow_loss=functools.partial(objective.flow_phase_loss, model=model, options=loss_options),
      main_loss=functools.partial(objective.main_phase_loss, model=model, options=loss_options,
                                  frame_ids=tuple(config.data.frame_ids)),
      predict_depth=functools.partial(objective.predict_depth, model=model),
      train_batches=train_batches,
      eval_batches=eval_batches,
      steps_per_epoch=int(steps_per_epoch),
      patterns=optim.phase_patterns(config),
      holds=optim.phase_holds(config),
      overwritten=pretrained.overwritten_by_load(config.model, config.init_from),
  )


def initialize_distributed(devices_cfg: ml_collections.ConfigDict) -> None:
  """``jax.distributed.initialize`` from ``config.devices``; call before any JAX computation.

  With ``distributed`` True and no coordinator address, JAX auto-detects the cluster
  (TPU pods, Slurm, Open MPI, Kubernetes).
  """
  if not (devices_cfg.distributed or devices_cfg.coordinator_address):
    return
  kwargs = {k: devices_cfg[k] for k in ('coordinator_address', 'num_processes', 'process_id',
                                        'local_device_ids') if devices_cfg[k] not in (None, '')}
  jax.distributed.initialize(**kwargs)


def build_phases(task: Task, params: PyTree,
                 optim_cfg: ml_collections.ConfigDict) -> tuple[step_lib.Phase, ...]:
  """The two phases, each with its trainable mask over ``params``' structure and its clipped
  Adam on that mask."""
  losses = {'flow': task.flow_loss, 'main': task.main_loss}
  masks = {name: partition.trainable_mask(params, task.patterns[name]) for name in optim.PHASES}
  holds = {name: tuple((partition.trainable_mask(params, patterns), steps)
                       for patterns, steps in task.holds.get(name, ()))
           for name in optim.PHASES}
  return tuple(
      step_lib.Phase(name=name, loss_fn=losses[name], mask=masks[name],
                     tx=optim.phase_optimizer(masks[name], optim_cfg.grad_clip_norm,
                                              optim_cfg.learning_rate, holds[name]))
      for name in optim.PHASES)


class _Validator:
  """AbsRel with per-image median scaling on the validation split (depth_metrics protocol)."""

  def __init__(self, task: Task, config: ml_collections.ConfigDict,
               mesh: step_lib.DataParallel):
    self.task = task
    self.config = config
    self.mesh = mesh
    self.predict = jax.jit(task.predict_depth) if task.predict_depth else None

  def __call__(self, variables: PyTree) -> dict[str, float]:
    if self.predict is None or self.task.eval_batches is None:
      return {}
    acc = depth_metrics.DepthAccumulator(min_depth=self.config.eval.min_depth,
                                         max_depth=self.config.eval.max_depth)
    size = self.config.eval.batch_size
    for batch in self.task.eval_batches():
      if 'depth_gt' not in batch:
        return {}
      images = np.asarray(batch['frames'])[:, 0]
      n = images.shape[0]
      if n < size:  # pad the last batch: one compiled shape for the whole split
        images = np.concatenate([images, np.repeat(images[-1:], size - n, axis=0)])
      disp = np.asarray(self.predict(variables, self.mesh.replicate(images)))[:n]
      scaled = depth_metrics.disp_to_scaled_disp(disp[..., 0], self.config.model.depth.min_depth,
                                                 self.config.model.depth.max_depth)
      acc.add_batch(scaled, np.asarray(batch['depth_gt']))
    return acc.summary() if acc.errors else {}


@dataclasses.dataclass
class _Reporter:
  """The host side of finished steps: the skip guard, the logging window, the validations,
  and the end-of-run summary built from them."""
  config: ml_collections.ConfigDict
  steps_per_epoch: int
  writer: metrics_writer.MetricsWriter
  bar: progress.ProgressBar
  checkpointer: ckpt_lib.Checkpointer
  window: list[dict[str, float]] = dataclasses.field(default_factory=list)
  last_train: dict[str, float] = dataclasses.field(default_factory=dict)
  evals: list[tuple[int, dict[str, float]]] = dataclasses.field(default_factory=list)

  def train_step(self, step: int, metrics: dict[str, jax.Array], outputs: dict[str, jax.Array],
                 frames: np.ndarray | None) -> None:
    host = {k: float(v) for k, v in jax.device_get(metrics).items()}
    self.last_train = host
    self._guard_skips(step, host)
    self.window.append(host)
    self.bar.update(1, {'loss': host['main/loss'], 'flow': host['flow/loss']})
    if (step % self.config.logging.every_steps == 0
        or step == self.config.optim.epochs * self.steps_per_epoch):
      means = {k: float(np.mean([w[k] for w in self.window])) for k in host}
      means.update(lr=host['lr'], total_skips=host['total_skips'])
      self.writer.scalars(step, means, 'train')
      self.window.clear()
    if frames is not None and 'disp0' in outputs:
      self.writer.depth_images(step, np.asarray(jax.device_get(outputs['disp0'])), frames)

  def _guard_skips(self, step: int, host: dict[str, float]) -> None:
    if not host['skipped']:
      return
    log.warning('step %d: non-finite loss or gradient, update skipped (%d in a row, %d in '
                'total)', step, host['consecutive_skips'], host['total_skips'])
    limit = self.config.optim.max_consecutive_skips
    if host['consecutive_skips'] >= limit:
      raise TrainingDivergedError(
          f'stopping at step {step}: {int(host["consecutive_skips"])} updates in a row had a '
          f'non-finite loss or gradient (optim.max_consecutive_skips={limit}). The last good '
          f'checkpoint is step {self.checkpointer.latest_step()} in '
          f'{self.checkpointer.directory}; check the data and consider a lower '
          'optim.learning_rate.')

  def validation(self, step: int, metrics: dict[str, float]) -> None:
    self.evals.append((step, metrics))
    self.writer.scalars(step, metrics, 'val')
    log.info('epoch %d (step %d): val %s', step // self.steps_per_epoch, step,
             ', '.join(f'{k}={v:.4f}' for k, v in metrics.items()
                       if k in depth_metrics.METRIC_NAMES))

  def summary(self, workdir: str, first_step: int, state: state_lib.TrainState, seconds: float,
              best: tuple[int | None, float | None]) -> progress.RunSummary:
    return progress.RunSummary(
        workdir=workdir, first_step=first_step, last_step=int(jax.device_get(state.step)),
        seconds=seconds, total_skips=int(jax.device_get(state.total_skips)),
        last_train=self.last_train, evals=self.evals,
        best_metric=self.config.checkpoint.best_metric, best_step=best[0], best_value=best[1],
        checkpoint_dir=self.checkpointer.directory)


# The random init runs once: on CPU, LLVM's optimisations take most of its compile and save
# nothing worth it at run time (docs/training.md, "Cost of a step").
_RUN_ONCE_CPU_OPTIONS = {'xla_backend_optimization_level': 0}


def _skips_init(task: Task, name: str, leaf: jax.ShapeDtypeStruct) -> bool:
  # Only floating leaves: their NaN placeholder is what _check_loaded looks for.
  return task.overwritten(name) and jnp.issubdtype(leaf.dtype, jnp.floating)


def _initial_variables(task: Task, mesh: step_lib.DataParallel, rng: jax.Array) -> PyTree:
  """``task.init_variables(rng)``, replicated over the mesh, except the leaves that
  ``task.load_pretrained`` overwrites: those are zero-memory NaN placeholders, and XLA drops
  their init from the program. A leaf's init depends on its path and ``rng`` alone, so the
  others are the full init's, bit for bit."""
  flat, treedef = jax.tree_util.tree_flatten_with_path(jax.eval_shape(task.init_variables, rng))
  shapes = [leaf for _, leaf in flat]
  fresh = [i for i, (path, leaf) in enumerate(flat)
           if not _skips_init(task, partition.path_str(path), leaf)]

  def init(key: jax.Array) -> list[jax.Array]:
    every = jax.tree_util.tree_leaves(task.init_variables(key))
    return [every[i] for i in fresh]

  lowered = jax.jit(init, out_shardings=mesh.replicated).lower(rng)
  options = _RUN_ONCE_CPU_OPTIONS if jax.default_backend() == 'cpu' else {}
  leaves = [np.broadcast_to(np.array(np.nan, leaf.dtype), leaf.shape) for leaf in shapes]
  for i, value in zip(fresh, lowered.compile(compiler_options=options)(rng)):
    leaves[i] = value
  return jax.tree_util.tree_unflatten(treedef, leaves)


def _check_loaded(task: Task, variables: PyTree) -> PyTree:
  """``variables`` after ``task.load_pretrained``; a leaf it was to overwrite but left at its
  placeholder (all NaN) is an error, never a silent NaN start."""
  named = ((partition.path_str(path), leaf)
           for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0])
  left = [name for name, leaf in named
          if _skips_init(task, name, leaf) and np.isnan(np.asarray(leaf)).all()]
  if left:
    raise RuntimeError(f'load_pretrained did not fill {len(left)} leaves that the task marks as '
                       f'overwritten (Task.overwritten), e.g. {left[:3]}')
  return variables


def _first_batch(task: Task, start_step: int) -> dict[str, np.ndarray]:
  """This process's batch for step ``start_step + 1``, from an iterator of its own."""
  batches = task.train_batches(start_step, jax.process_index(), jax.process_count())
  try:
    return next(batches)
  finally:
    getattr(batches, 'close', lambda: None)()


def _compile_in_background(step: Callable, state_spec: PyTree,
                           batch_spec: PyTree) -> concurrent.futures.Future:
  """Starts compiling ``step`` for these shapes on a thread; ``result()`` waits for it.

  The initialisation, the checkpoint loading and the first validation then run while XLA
  compiles the step (docs/training.md, "Cost of a step"). The program lands in jit's caches: the
  first call with the same shapes, shardings and weak types finds it, and any other call
  compiles as before. A failure surfaces at ``result()``. The thread is a daemon, so an error
  elsewhere does not wait for the compile to end.
  """
  future: concurrent.futures.Future = concurrent.futures.Future()

  def compile_step() -> None:
    try:
      future.set_result(step.lower(state_spec, batch_spec).compile())
    except BaseException as e:  # pylint: disable=broad-exception-caught
      future.set_exception(e)

  threading.Thread(target=compile_step, name='compile-train-step', daemon=True).start()
  return future


def _log_malloc(library: str) -> None:
  """On CPU: which malloc the process runs with, and what a caching one gives."""
  if library in xla_cpu.CACHING_MALLOCS:
    log.info('malloc: %s', library)
  else:
    log.info('malloc: %s; on CPU a preloaded caching malloc makes the step faster, e.g. '
             'LD_PRELOAD=libtcmalloc_minimal.so.4 (docs/training.md, "The malloc on CPU")',
             library)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, *,
                       task: Task | None = None,
                       resume: bool | None = None) -> progress.RunSummary:
  """Trains ``config`` in ``workdir``; returns the run summary (``summary.format()`` prints it).

  Args:
    config: a full config (``configs/default.py`` fields).
    workdir: checkpoints, ``metrics.csv``, TensorBoard events and images go here.
    task: the model/objective/data to train; default :func:`endofast3r_task`.
    resume: None resumes from the workdir when it holds a checkpoint; True requires one;
      False refuses to overwrite one.
  """
  t_start = time.time()
  os.makedirs(workdir, exist_ok=True)
  is_main = jax.process_index() == 0

  # ---------------------------------------------------------------- devices
  mesh = step_lib.DataParallel.create()
  mesh.check_batch_size(config.optim.batch_size)  # hence by the processes too (equal devices each)
  log.info('data mesh: %d devices on %d process(es); global batch %d', mesh.num_devices,
           jax.process_count(), config.optim.batch_size)
  if jax.default_backend() == 'cpu':
    _log_malloc(xla_cpu.malloc_library())

  # ---------------------------------------------------------------- task and state
  task = task or endofast3r_task(config)
  # One trace of the init for its shapes here and its program in _initial_variables.
  task = dataclasses.replace(task, init_variables=jax.jit(task.init_variables))
  steps_per_epoch = task.steps_per_epoch
  total_steps = config.optim.epochs * steps_per_epoch
  init_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
  abstract_vars = jax.eval_shape(task.init_variables, init_rng)
  phases = build_phases(task, abstract_vars['params'], config.optim)
  txs = {p.name: p.tx for p in phases}
  create_state = lambda variables: state_lib.create(variables, txs, train_rng)
  abstract_state = mesh.abstract(jax.eval_shape(create_state, abstract_vars))

  checkpointer = ckpt_lib.Checkpointer.from_config(workdir, config.checkpoint)
  latest = checkpointer.latest_step()
  if resume and latest is None:
    raise FileNotFoundError(f'--resume: no checkpoint in {checkpointer.directory}')
  if resume is False and latest is not None:
    raise FileExistsError(f'{checkpointer.directory} already holds step {latest}; resume or '
                          'choose another workdir')
  state = None
  if latest is not None:
    state, position = checkpointer.restore(abstract_state, latest)
    if position.get('steps_per_epoch') not in (None, steps_per_epoch):
      log.warning('resuming with %d steps per epoch; the checkpoint was written with %s',
                  steps_per_epoch, position['steps_per_epoch'])
    log.info('resumed from %s at step %d', checkpointer.directory, latest)
  start_step = 0 if state is None else int(jax.device_get(state.step))

  # ---------------------------------------------------------------- step and state
  schedule = optim.schedule_from_config(config.optim, steps_per_epoch)
  train_step = mesh.jit_step(step_lib.make_train_step(phases, schedule))
  compiling = _compile_in_background(
      train_step, abstract_state if state is None else mesh.abstract(state),
      mesh.batch_spec(_first_batch(task, start_step)))

  if state is None:
    variables = _initial_variables(task, mesh, init_rng)
    variables = mesh.replicate(_check_loaded(task, task.load_pretrained(variables)))
    state = jax.jit(create_state, out_shardings=mesh.replicated)(variables)

  # ---------------------------------------------------------------- writers, data
  validate = _Validator(task, config, mesh)
  writer = metrics_writer.MetricsWriter(
      workdir, tensorboard=config.logging.tensorboard, use_csv=config.logging.csv,
      resume_step=start_step if latest is not None else None, active=is_main)
  batches = task.train_batches(start_step, jax.process_index(), jax.process_count())
  bar = progress.ProgressBar(total_steps, start_step,
                             enabled=config.logging.progress_bar and is_main)
  reporter = _Reporter(config, steps_per_epoch, writer, bar, checkpointer)
  config_json = json.loads(config.to_json_best_effort())
  images_every = config.logging.images_every_steps

  # ---------------------------------------------------------------- loop
  with tqdm_logging.logging_redirect_tqdm():
    try:
      if start_step == 0 and config.eval.validate_at_start:
        # The starting point (the pretrained models, or random init) as a baseline; no
        # checkpoint holds step 0, so it cannot be the best one.
        val_metrics = validate(state.variables)
        if val_metrics:
          reporter.validation(0, val_metrics)
      compiling.result()
      pending = None  # a step's results, fetched one step late so that dispatch never waits
      for step in range(start_step + 1, total_steps + 1):
        local = next(batches)
        state, metrics, outputs = train_step(state, mesh.shard_batch(local))
        if pending is not None:
          reporter.train_step(*pending)
        frames = local['frames'][:, 0] if images_every and step % images_every == 0 else None
        pending = (step, metrics, outputs, frames)
        epoch_end = step % steps_per_epoch == 0 or step == total_steps
        if not (epoch_end or step % config.checkpoint.every_steps == 0):
          continue
        reporter.train_step(*pending)
        pending = None
        val_metrics = validate(state.variables) if epoch_end else {}
        if val_metrics:
          reporter.validation(step, val_metrics)
        position = {'step': step, 'epoch': step // steps_per_epoch,
                    'steps_per_epoch': steps_per_epoch, 'global_batch': config.optim.batch_size}
        checkpointer.save(state, data_position=position, config_json=config_json,
                          metrics={k: v for k, v in val_metrics.items()
                                   if isinstance(v, float) and math.isfinite(v)}
                          if val_metrics else None)
      if pending is not None:
        reporter.train_step(*pending)
      best = checkpointer.best()
    finally:
      getattr(batches, 'close', lambda: None)()
      bar.close()
      checkpointer.close()
      writer.close()
  return reporter.summary(workdir, start_step, state, time.time() - t_start, best)
