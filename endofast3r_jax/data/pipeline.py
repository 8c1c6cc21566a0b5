"""The host input pipeline: split file → samples → augmented, sharded, prefetched batches.

Batch schema (numpy, one dict per step)::

  frames      [B, F, H, W, 3] float32  raw frames in [0, 1], frame ids in config.data.frame_ids
                                       order (target 0 first); the losses use these
  frames_aug  [B, F, H, W, 3] float32  the same, colour-jittered (training only); the networks
                                       see these. Flips apply to both.
  K, K_inv    [B, 3, 3] float32        intrinsics at H×W (scale s: rows 0-1 divided by 2^s)
  depth_gt    [B, h, w] float32        optional: GT depth (mm, 0 = invalid) at the GT's own
                                       resolution (SCARED 1024×1280, synthetic H×W)
  pose_gt     [B, F, 4, 4] float32     optional: pose_gt[:, i] maps frame-0 camera points into
                                       frame f_i (cam_T_cam; identity for f = 0)
  index       [B] int64                the samples' line numbers in their split (0-based)

Order: epoch e visits the split in the permutation drawn from (seed, e); global step s is
batch ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch`` (the last partial batch of an
epoch is dropped, as the reference's ``drop_last``). Augmentation of a sample draws from an RNG
seeded by (seed, epoch, line index), so any step, on any host, with any worker count,
reproduces the same batch: resuming at step s yields exactly the batches s, s+1, … .
Host p of P takes rows [p·B/P, (p+1)·B/P) of the global batch B = config.optim.batch_size.

Samples are decoded and augmented by ``config.data.num_workers`` threads (OpenCV and numpy
release the GIL) and ``config.data.prefetch`` batches are kept in flight. A worker's error is
re-raised in the consumer's thread with the step and sample named; closing the iterator (or
leaving its ``with`` block, or finishing it) cancels the work still queued.
"""

from __future__ import annotations

import collections
import concurrent.futures
import pathlib
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from endofast3r_jax.data import augment
from endofast3r_jax.data import hamlyn
from endofast3r_jax.data import scared
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data import stereomis
from endofast3r_jax.data import synthetic
from endofast3r_jax.data.errors import DataError

Batch = dict[str, np.ndarray]


def build_dataset(data_cfg, split_file: str | pathlib.Path, frame_ids: Sequence[int],
                  with_gt: bool = False):
  """The dataset object of ``data_cfg.dataset`` over one split file (see each loader)."""
  kind = data_cfg.dataset
  if kind == 'synthetic':
    synthetic.ensure(data_cfg)
  path = splits_lib.resolve(data_cfg, split_file)
  lines = splits_lib.read_split(path)
  size = dict(frame_ids=frame_ids, height=data_cfg.height, width=data_cfg.width)
  if kind == 'scared':
    depth = scared.scene_points_depth_fn(data_cfg.root) if with_gt else None
    return scared.ScaredDataset(data_cfg.root, lines, image_ext=data_cfg.image_ext,
                                depth_fn=depth, **size)
  if kind == 'synthetic':
    return scared.ScaredDataset(
        data_cfg.root, lines, image_ext='.png', **size,
        depth_fn=synthetic.depth_fn(data_cfg.root) if with_gt else None,
        pose_fn=synthetic.pose_fn(data_cfg.root) if with_gt else None)
  if kind == 'hamlyn':
    return hamlyn.HamlynDataset(data_cfg.root, lines, with_depth=with_gt, **size)
  if kind == 'stereomis':
    return stereomis.StereoMISDataset(data_cfg.root, lines, with_pose=with_gt, **size)
  raise ValueError(f'config.data.dataset: unknown dataset {kind!r} '
                   '(scared | synthetic | hamlyn | stereomis)')


def _train_dataset(config):
  # The oracle-pose ablation (loss.pose_source) needs the GT of the training frames.
  with_gt = config.loss.pose_source == 'ground_truth'
  return build_dataset(config.data, config.data.train_split, config.data.frame_ids,
                       with_gt=with_gt)


def steps_per_epoch(config) -> int:
  """``config.optim.steps_per_epoch`` or ⌊len(train split) / global batch⌋ (drop-last)."""
  if config.optim.steps_per_epoch:
    return int(config.optim.steps_per_epoch)
  if config.data.dataset == 'synthetic':
    synthetic.ensure(config.data)
  path = splits_lib.resolve(config.data, config.data.train_split)
  steps = len(splits_lib.read_split(path)) // config.optim.batch_size
  if steps < 1:
    raise DataError(f'{path}: fewer samples than one batch of {config.optim.batch_size}')
  return steps


def epoch_permutation(seed: int, epoch: int, size: int) -> np.ndarray:
  """The visiting order of epoch ``epoch``: a permutation of range(size) from (seed, epoch)."""
  return np.random.default_rng([seed, epoch]).permutation(size)


def check_batch_splits(batch_size: int, parts: int, what: str) -> None:
  """Raises unless the global batch splits evenly into ``parts`` (devices or processes)."""
  if batch_size % parts:
    raise ValueError(f'config.optim.batch_size={batch_size} is not divisible by the {parts} '
                     f'{what}')


def host_rows(batch_size: int, process_index: int, process_count: int) -> slice:
  """This host's rows of the global batch."""
  check_batch_splits(batch_size, process_count, 'processes')
  per_host = batch_size // process_count
  return slice(process_index * per_host, (process_index + 1) * per_host)


def collate(samples: Sequence[dict[str, np.ndarray]]) -> Batch:
  """Stacks per-sample dicts into a batch dict (every sample must have the same keys)."""
  return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


class BatchIterator:
  """Iterates over batches built by a thread pool, ``prefetch`` batches ahead, in order.

  ``plan`` yields (label, [(load_fn, arg), …]) for each batch; ``load_fn(arg)`` builds one
  sample dict. Use as ``with train_batches(...) as it: for batch in it: ...`` or call
  ``close()``; it also closes itself when exhausted.
  """

  def __init__(self, plan: Iterator[tuple[str, list[tuple[Callable[[Any], dict], Any]]]],
               num_workers: int, prefetch: int):
    self._plan = plan
    self._pool = concurrent.futures.ThreadPoolExecutor(max(1, num_workers),
                                                       thread_name_prefix='data')
    self._queue: collections.deque = collections.deque()
    self._prefetch = max(1, prefetch)
    self._closed = False

  def _fill(self) -> None:
    while len(self._queue) < self._prefetch:
      try:
        label, jobs = next(self._plan)
      except StopIteration:
        return
      self._queue.append((label, [self._pool.submit(fn, arg) for fn, arg in jobs]))

  def __iter__(self) -> 'BatchIterator':
    return self

  def __next__(self) -> Batch:
    if self._closed:
      raise StopIteration
    self._fill()
    if not self._queue:
      self.close()
      raise StopIteration
    label, futures = self._queue.popleft()
    samples = []
    for i, future in enumerate(futures):
      try:
        samples.append(future.result())
      except Exception as e:
        self.close()
        if isinstance(e, DataError):
          raise DataError(f'{label}, sample {i}: {e}') from e
        raise RuntimeError(f'{label}, sample {i}: data worker failed: {e!r}') from e
    self._fill()
    try:
      return collate(samples)
    except ValueError as e:
      self.close()
      shapes = {k: [s[k].shape for s in samples] for k in samples[0]}
      raise DataError(f'{label}: samples of different shapes cannot be batched: {shapes}') from e

  def close(self, wait: bool = True) -> None:
    """Cancels queued work and stops the workers (waiting for running samples if ``wait``)."""
    if not self._closed:
      self._closed = True
      self._queue.clear()
      self._pool.shutdown(wait=wait, cancel_futures=True)

  def __enter__(self) -> 'BatchIterator':
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def __del__(self) -> None:
    self.close(wait=False)


def train_batches(config, *, start_step: int = 0, process_index: int = 0,
                  process_count: int = 1, num_steps: int | None = None) -> BatchIterator:
  """Augmented training batches for global steps ``start_step, start_step + 1, …``.

  Runs to ``config.optim.epochs × steps_per_epoch`` steps, or ``num_steps`` from ``start_step``.
  """
  dataset = _train_dataset(config)
  spe = steps_per_epoch(config)
  total = config.optim.epochs * spe
  stop = total if num_steps is None else min(total, start_step + num_steps)
  rows = host_rows(config.optim.batch_size, process_index, process_count)
  batch, seed, aug_cfg = config.optim.batch_size, config.seed, config.data.augment

  def load(arg: tuple[int, int]) -> dict[str, np.ndarray]:
    epoch, index = arg
    sample = augment.augment_sample(dataset.load(index),
                                    np.random.default_rng([seed, epoch, index]), aug_cfg)
    sample['index'] = np.int64(index)
    return sample

  def plan():
    for step in range(start_step, stop):
      epoch, position = divmod(step, spe)
      order = epoch_permutation(seed, epoch, len(dataset))
      indices = order[position * batch:(position + 1) * batch][rows]
      yield f'train step {step} (epoch {epoch})', [(load, (epoch, int(i))) for i in indices]

  return BatchIterator(plan(), config.data.num_workers, config.data.prefetch)


def eval_batches(config, split_file: str | pathlib.Path, batch_size: int, *,
                 frame_ids: Sequence[int] = (0,), with_gt: bool = True) -> BatchIterator:
  """Un-augmented batches of a split, in file order, the last one possibly short.

  ``frames_aug`` equals ``frames``. ``frame_ids`` defaults to the target frame only (depth
  evaluation); pass ``(0, 1)`` for pose pairs. ``depth_gt``/``pose_gt`` are included when the
  dataset has them and ``with_gt``. A batch never mixes GT sizes (Hamlyn's vary by sequence):
  a size change starts a new batch.
  """
  dataset = build_dataset(config.data, split_file, frame_ids, with_gt=with_gt)

  def load(index: int) -> dict[str, np.ndarray]:
    sample = dataset.load(index)
    sample['frames_aug'] = sample['frames']
    sample['index'] = np.int64(index)
    return sample

  group_key = getattr(dataset, 'group_key', lambda i: 0)

  def plan():
    start = 0
    while start < len(dataset):
      stop = start + 1
      while stop < min(len(dataset), start + batch_size) and group_key(stop) == group_key(start):
        stop += 1
      yield (f'{pathlib.Path(str(split_file)).name} lines {start + 1}-{stop}',
             [(load, i) for i in range(start, stop)])
      start = stop

  return BatchIterator(plan(), config.data.num_workers, config.data.prefetch)
