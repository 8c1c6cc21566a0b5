"""Checks that run before anything is built: every path a command will read, and the
pretrained checkpoints that a config needs.

Each ``*_problems`` function returns messages (none when all is well), each naming the config
field or flag and the path; :func:`require` raises them together as one
:class:`~endofast3r_jax.errors.ConfigError`. Of each split they read the file and its first
and last samples, so they take well under a second on a local disk.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import os
from typing import Any

import ml_collections

from endofast3r_jax.errors import ConfigError, UserError

# Modules that import JAX are imported inside the functions below: the entry points run these
# checks before they import JAX.

# The pretrained checkpoints of config.model, as '<section>.<field>'.
CHECKPOINT_FIELDS = ('depth.checkpoint', 'pose.checkpoint',
                     'flow.position_encoder_checkpoint', 'flow.position_checkpoint',
                     'flow.transform_encoder_checkpoint', 'flow.transform_checkpoint')


def require(problems: Sequence[str]) -> None:
  """Raises ConfigError with one line per problem, if there is any."""
  if problems:
    raise ConfigError('\n'.join(problems))


def checkpoint_problems(model_cfg: ml_collections.ConfigDict, init_from: str = '') -> list[str]:
  """``config.model``'s pretrained checkpoints: a path given must be a file, and an empty one
  is refused unless ``model.allow_random_init`` (random weights are not an Endo-FASt3r run).

  With ``init_from`` (``config.init_from``, the released Endo-FASt3r folder, which holds every
  network) the folder must hold every released file and the checkpoint paths must be empty.
  """
  paths = {f'model.{field}': model_cfg[field.split('.')[0]][field.split('.')[1]]
           for field in CHECKPOINT_FIELDS}
  if init_from:
    given = [name for name, path in paths.items() if path]
    return released_problems('init_from', init_from) + (
        [f'{", ".join(given)}: leave empty with init_from, whose folder holds every network']
        if given else [])
  problems = [f'{name}: {path} is not a file' for name, path in paths.items()
              if path and not os.path.isfile(path)]
  empty = [name for name, path in paths.items() if not path]
  if empty and not model_cfg.allow_random_init:
    problems.append(f'{", ".join(empty)} {"is" if len(empty) == 1 else "are"} empty: this config '
                    'starts from the official pretrained weights (README, "Training on SCARED '
                    'with the official weights"); pass their paths, or '
                    '--config.model.allow_random_init=True to start from random weights')
  for prefix in ('position', 'transform'):
    encoder = model_cfg.flow[f'{prefix}_encoder_checkpoint']
    decoder = model_cfg.flow[f'{prefix}_checkpoint']
    if bool(encoder) != bool(decoder) and model_cfg.allow_random_init:
      problems.append(f'model.flow: give both {prefix}_encoder_checkpoint and {prefix}_checkpoint, '
                      f'or neither (got {encoder!r}, {decoder!r})')
  return problems


def released_problems(flag: str, folder: str) -> list[str]:
  """``folder`` must hold every file of the released Endo-FASt3r model (each missing one is
  named)."""
  from endofast3r_jax.weights import endofast3r  # pylint: disable=g-import-not-at-top
  return endofast3r.released_file_problems(flag, folder)


def root_problems(data_cfg: ml_collections.ConfigDict, *, must_exist: bool = True) -> list[str]:
  """``data.root`` must be set and, with ``must_exist`` (all but a synthetic set that training
  generates into it), be a folder."""
  if not data_cfg.root:
    return ['data.root is empty: pass --config.data.root=PATH (the layouts: docs/data.md)']
  if must_exist and not os.path.isdir(data_cfg.root):
    return [f'data.root: {data_cfg.root} is not a folder']
  return []


def sample_problems(make_dataset: Callable[[], Any]) -> list[str]:
  """Builds a dataset (its split file is read) and loads its first and last samples: every
  file that they name."""
  try:
    dataset = make_dataset()
    for index in sorted({0, len(dataset) - 1}):
      dataset.load(index)
  except UserError as e:
    return [str(e)]
  return []


def train_problems(config: ml_collections.ConfigDict) -> list[str]:
  """What ``train.py`` reads: the train and validation splits' files and the checkpoints."""
  problems = root_problems(config.data, must_exist=config.data.dataset != 'synthetic')
  if not problems:
    from endofast3r_jax.data import pipeline  # pylint: disable=g-import-not-at-top
    gt_poses = config.loss.pose_source == 'ground_truth'
    problems = sample_problems(lambda: pipeline.build_dataset(
        config.data, config.data.train_split, config.data.frame_ids, with_gt=gt_poses))
    problems += sample_problems(lambda: pipeline.build_dataset(
        config.data, config.data.val_split, (0,), with_gt=True))
  return problems + checkpoint_problems(config.model, config.init_from)


def run_problems(flag: str, path: str) -> list[str]:
  """``path`` must be a run workdir (or its checkpoints/ folder) holding a checkpoint."""
  from endofast3r_jax.training import checkpoint  # pylint: disable=g-import-not-at-top
  if not os.path.isdir(path):
    return [f'{flag}: {path} is not a folder']
  directory = checkpoint.checkpoint_dir(path)
  if not any(name.isdigit() for name in os.listdir(directory)):
    return [f'{flag}: no checkpoint in {directory}']
  return []


def file_problems(flag: str, path: str | None) -> list[str]:
  if not path:
    return [f'{flag} is required']
  return [] if os.path.isfile(path) else [f'{flag}: {path} is not a file']


def _sequence_problems(config: ml_collections.ConfigDict) -> list[str]:
  """The trajectory splits of the pose protocol and their ground-truth poses."""
  from endofast3r_jax.data import splits  # pylint: disable=g-import-not-at-top
  from endofast3r_jax.evaluation import protocols  # pylint: disable=g-import-not-at-top
  try:
    sequences = protocols.pose_sequences(config)
  except FileNotFoundError as e:
    return [str(e)]
  problems = []
  for seq in sequences:
    split = f'test_files_sequence{seq}.txt'
    problems += sample_problems(lambda: protocols.scared_like_dataset(config, split, (0, 1))[0])
    gt = splits.resolve(config.data, f'gt_poses_sq{seq}.npz')
    if not gt.is_file():
      problems.append(f'{gt}: ground-truth poses of trajectory {seq} not found')
  return problems


def eval_problems(config: ml_collections.ConfigDict, *, depth: bool, pose: bool,
                  hamlyn_root: str | None = None,
                  stereomis_root: str | None = None) -> list[str]:
  """What ``eval.py`` reads for the depth and/or pose protocols of ``config.data.dataset`` and
  the extra Hamlyn / StereoMIS roots (the model's own files are the caller's to check)."""
  from endofast3r_jax.evaluation import protocols  # pylint: disable=g-import-not-at-top
  data = config.data
  problems = root_problems(data)
  if problems:
    return problems
  if data.dataset in ('scared', 'synthetic') and depth:
    problems += sample_problems(
        lambda: protocols.scared_like_dataset(config, data.test_split, (0,))[0])
    if data.gt_depths and not os.path.isfile(data.gt_depths):
      problems.append(f'data.gt_depths: {data.gt_depths} is not a file')
  if data.dataset in ('scared', 'synthetic') and pose:
    problems += _sequence_problems(config)
  if hamlyn_root and depth and not os.path.isdir(hamlyn_root):
    problems.append(f'--hamlyn_root: {hamlyn_root} is not a folder')
  stereomis = stereomis_root or (data.root if data.dataset == 'stereomis' else None)
  if stereomis and pose:
    sequence = os.path.join(stereomis, data.stereomis.sequence)
    if not os.path.isdir(sequence):
      problems.append(f'{sequence}: StereoMIS sequence {data.stereomis.sequence} not found')
  return problems
