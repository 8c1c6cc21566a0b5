"""Evaluate Endo-FASt3r by the paper's protocols (Table 1, Table 3) and write a report.

A trained run (the params-only item of its orbax checkpoints)::

    python eval.py --config configs/scared.py --checkpoint runs/scared \\
        --config.data.root=/data/SCARED --config.data.gt_depths=/data/SCARED/gt_depths.npz \\
        [--hamlyn_root=/data/hamlyn] [--stereomis_root=/data/StereoMIS]

The released Endo-FASt3r model (``best_weights_2025.zip`` unpacked: depth_model.pth, pose.pth
and the four flow-net files), every protocol, no training::

    python eval.py --config configs/scared.py --weights_folder best_weights_2025 \\
        --config.data.root=/data/SCARED --config.data.gt_depths=/data/SCARED/gt_depths.npz

Zero-shot rows of Table 1 (official checkpoints, no training), alone or beside a run::

    python eval.py --config configs/scared.py --zero_shot dav2 --dav2_checkpoint depth_anything_v2_vits.pth ...
    python eval.py --config configs/scared.py --zero_shot reloc3r --reloc3r_checkpoint Reloc3r-512.pth ...
    python eval.py --config configs/scared.py --checkpoint runs/scared \\
        --dav2_checkpoint depth_anything_v2_vits.pth --reloc3r_checkpoint Reloc3r-512.pth ...

Saved relative poses (npz, key ``data``, [N, 4, 4])::

    python eval.py pose --pred pred_poses_sq1.npz --gt gt_poses_sq1.npz

Every table has the sanity baselines' rows and the depth predictions' image dependence.
The markdown table (Table 1's columns) is printed and written with a JSON file to
``--out`` (default: the checkpoint directory), with TUM trajectories, trajectory plots and
depth colour maps under ``<out>/eval_exports``. See docs/evaluation.md.
"""

from __future__ import annotations

import copy
import os

from absl import app
from absl import flags
from ml_collections import config_flags

from endofast3r_jax import cli
from endofast3r_jax import compile_cache
from endofast3r_jax import preflight

_CONFIG = config_flags.DEFINE_config_file('config', None, 'Config file (configs/*.py).',
                                          lock_config=False)
_CHECKPOINT = flags.DEFINE_string('checkpoint', None, 'Run workdir or its checkpoints/ folder.')
_WEIGHTS = flags.DEFINE_string('weights_folder', None, 'The released Endo-FASt3r folder '
                               '(depth_model.pth, pose.pth, the four flow-net files).')
_STEP = flags.DEFINE_string('step', None, 'Checkpoint step: a number, "best", or latest if unset.')
_OUT = flags.DEFINE_string('out', None, 'Report folder (default: the checkpoint directory, or '
                           'its eval_step_<N> with --step, so that the latest step\'s report '
                           'stays).')
_ZERO_SHOT = flags.DEFINE_enum('zero_shot', None, ['dav2', 'reloc3r'],
                               'Evaluate an official foundation model with no training.')
_DAV2 = flags.DEFINE_string('dav2_checkpoint', None, 'depth_anything_v2_vits.pth or HF safetensors.')
_RELOC3R = flags.DEFINE_string('reloc3r_checkpoint', None, 'Reloc3r-512.pth or model.safetensors.')
_HAMLYN = flags.DEFINE_string('hamlyn_root', None, 'Also evaluate Hamlyn depth from this root.')
_STEREOMIS = flags.DEFINE_string('stereomis_root', None, 'Also evaluate StereoMIS P3 pose.')
_MERGE = flags.DEFINE_bool('merge_adapters', False, 'Fold adapters into the kernels first.')
_PUBLISHED = flags.DEFINE_bool('published', False, 'Add the paper\'s rows to the table.')
_PRED = flags.DEFINE_string('pred', None, '`pose` command: predicted relative poses (npz).')
_GT = flags.DEFINE_string('gt', None, '`pose` command: ground-truth relative poses (npz).')
_SNIPPET = flags.DEFINE_integer('snippet_length', 5, '`pose` command: points per snippet.')


def pose_command() -> None:
  """``eval.py pose --pred P.npz --gt G.npz``: snippet ATE / RE of saved relative poses."""
  from endofast3r_jax.evaluation import pose_metrics
  from endofast3r_jax.evaluation import protocols
  if not _PRED.value or not _GT.value:
    raise app.UsageError('eval.py pose needs --pred and --gt')
  pred = protocols.load_relative_poses(_PRED.value)
  gt = protocols.load_relative_poses(_GT.value)
  res = pose_metrics.evaluate_relative_poses(pred, gt, _SNIPPET.value)
  print(f'{_PRED.value} vs {_GT.value}')
  print(protocols.format_pose(res))


def _zero_shot(config, model: str):
  """(predictor, no extras, its export folder name) of a zero-shot foundation model."""
  from endofast3r_jax.evaluation import predictors
  if model == 'dav2':
    if not _DAV2.value:
      raise app.UsageError('--zero_shot dav2 needs --dav2_checkpoint')
    return predictors.zero_shot_dav2(_DAV2.value, config), {}, 'zero_shot_dav2'
  if not _RELOC3R.value:
    raise app.UsageError('--zero_shot reloc3r needs --reloc3r_checkpoint')
  return predictors.zero_shot_reloc3r(_RELOC3R.value, config), {}, 'zero_shot_reloc3r'


def _predictors(config):
  """([(predictor, Table-1 extras, export folder name)], output folder) for the flags given.

  The first predictor is the run's (or the ``--zero_shot`` model's) and carries the baselines;
  a run is followed by the zero-shot models whose checkpoints are given.
  """
  if _ZERO_SHOT.value:
    predictor, extras, _ = _zero_shot(config, _ZERO_SHOT.value)
    return [(predictor, extras, '')], _OUT.value or f'runs/zero_shot_{_ZERO_SHOT.value}'
  if not (_CHECKPOINT.value or _WEIGHTS.value):
    raise app.UsageError('give --checkpoint (a run), --weights_folder (the released model), '
                         '--zero_shot, or the `pose` command')
  if _CHECKPOINT.value and _WEIGHTS.value:
    raise app.UsageError('give --checkpoint or --weights_folder, not both')
  trained = _trained(config)
  zero_shot = [_zero_shot(config, m) for m, path in (('dav2', _DAV2.value),
                                                     ('reloc3r', _RELOC3R.value)) if path]
  return [trained, *zero_shot], _OUT.value or _default_out()


def _default_out() -> str:
  if not _CHECKPOINT.value:
    return 'runs/released_weights'
  if _STEP.value is None:
    return _CHECKPOINT.value
  return os.path.join(_CHECKPOINT.value, f'eval_step_{_STEP.value}')


def _trained(config):
  """(predictor, Table-1 extras, export folder name) of the run of --checkpoint or the
  released model of --weights_folder."""
  from endofast3r_jax.evaluation import predictors
  if _WEIGHTS.value:
    model, variables, built = predictors.load_released(config, _WEIGHTS.value,
                                                       merge_adapters=_MERGE.value)
    name = f'Endo-FASt3r (released, {_WEIGHTS.value})'
  else:
    step = _STEP.value
    step = int(step) if step is not None and step.isdigit() else step
    model, variables, built = predictors.load_trained(config, _CHECKPOINT.value, step,
                                                      merge_adapters=_MERGE.value)
    name = (f'Endo-FASt3r ({_CHECKPOINT.value})' if step is None
            else f'Endo-FASt3r ({_CHECKPOINT.value}, step {step})')
  predictor = predictors.trained(built, model, variables, name=name)
  total, trainable = predictors.depth_parameter_counts(variables, config)
  import numpy as np
  probe = np.zeros((1, config.data.height, config.data.width, 3), np.float32)
  extras = {'total_m': total, 'train_m': trainable,
            'speed_ms': predictors.latency_ms(predictor.depth, probe)}
  return predictor, extras, ''


def _with_dataset(config, dataset: str, root: str, split: str):
  config = copy.deepcopy(config)
  with config.unlocked():
    config.data.dataset, config.data.root, config.data.split = dataset, root, split
    config.data.split_dir = ''
  return config


def evaluate(predictor, extras: dict, config, exports: str | None, scored: set) -> dict:
  """Every protocol that the config (and the extra dataset roots) allow for one predictor.

  The baselines are scored with the first predictor that runs a protocol (``scored`` holds
  the protocols done).
  """
  from endofast3r_jax.evaluation import protocols
  results = {'method': predictor.name, 'depth': {}, 'pose': {}, **extras}

  def sub(name):
    return os.path.join(exports, name) if exports else None

  def first(*protocol):
    new = protocol not in scored
    scored.add(protocol)
    return new

  dataset = config.data.dataset
  if dataset in ('scared', 'synthetic'):
    label = 'SCARED' if dataset == 'scared' else 'synthetic'
    if predictor.depth is not None:
      print(f'== {label} depth')
      results['depth'][label] = protocols.scared_depth(
          predictor, config, with_baselines=first('depth', label),
          export_dir=sub(f'{dataset}_depth'))
      print(protocols.format_depth(results['depth'][label]))
    if predictor.pose is not None:
      results['pose'][label] = {}
      for seq in protocols.pose_sequences(config):
        print(f'== {label} pose, trajectory {seq}')
        res = protocols.scared_pose(predictor, config, seq,
                                    with_baselines=first('pose', label, seq),
                                    export_dir=sub('trajectories'))
        results['pose'][label][str(seq)] = res
        print(protocols.format_pose(res))
  hamlyn_root = _HAMLYN.value or (config.data.root if dataset == 'hamlyn' else None)
  if hamlyn_root and predictor.depth is not None:
    print('== Hamlyn depth')
    results['depth']['Hamlyn'] = protocols.hamlyn_depth(
        predictor, _with_dataset(config, 'hamlyn', hamlyn_root, 'hamlyn'),
        with_baselines=first('depth', 'Hamlyn'), export_dir=sub('hamlyn_depth'))
    print(protocols.format_depth(results['depth']['Hamlyn']))
  stereomis_root = _STEREOMIS.value or (config.data.root if dataset == 'stereomis' else None)
  if stereomis_root and predictor.pose is not None:
    print('== StereoMIS pose')
    res = protocols.stereomis_pose(predictor, _with_dataset(config, 'stereomis', stereomis_root,
                                                            'stereomis'),
                                   with_baselines=first('pose', 'StereoMIS'),
                                   export_dir=sub('trajectories'))
    results['pose']['StereoMIS'] = {res.pop('sequence'): res}
    print(protocols.format_pose(res))
  return results


def run(config) -> dict:
  """Every predictor the flags give through :func:`evaluate`; writes and returns the results.

  The first predictor's results are the top level, the zero-shot models evaluated beside a
  run go under ``zero_shot`` (by name); the table has every row, zero-shot rows first.
  """
  from endofast3r_jax.evaluation import report
  methods, out_dir = _predictors(config)
  exports = os.path.join(out_dir, 'eval_exports') if config.eval.export_images else None
  scored = set()
  evaluated = []
  for predictor, extras, folder in methods:
    print(f'==== {predictor.name}')
    evaluated.append(evaluate(predictor, extras, config,
                              os.path.join(exports, folder) if exports else None, scored))
  results, others = evaluated[0], evaluated[1:]
  if others:
    results['zero_shot'] = {r['method']: r for r in others}
  rows = report.group_by_dataset([row for r in [*others, results]
                                  for row in report.rows_from_results(r, r['method'])])
  if _PUBLISHED.value:
    rows += list(report.PUBLISHED)
  table = report.table1_markdown(rows)
  print('\n' + table)
  os.makedirs(out_dir, exist_ok=True)
  with open(os.path.join(out_dir, 'eval_results.md'), 'w', encoding='utf-8') as f:
    f.write(table)
  report.write_json(os.path.join(out_dir, 'eval_results.json'),
                    {**results, 'config': config.to_dict()})
  print(f'wrote {os.path.join(out_dir, "eval_results.md")} and eval_results.json')
  return results


def main(argv: list[str]) -> None:
  if len(argv) > 2 or (len(argv) == 2 and argv[1] != 'pose'):
    raise app.UsageError(f'unknown arguments {argv[1:]}; the only command is `pose`')
  if len(argv) == 2:
    pose_command()
    return
  config = _CONFIG.value
  if config is None:
    raise app.UsageError('--config is required (e.g. configs/scared.py)')
  preflight.require(_preflight_problems(config))
  compile_cache.enable(config.compile_cache_dir)
  run(config)


def _preflight_problems(config) -> list[str]:
  """Every file that the flags and the config name, checked before any model is built."""
  checkpoints = {'dav2': _DAV2, 'reloc3r': _RELOC3R}
  if _ZERO_SHOT.value:
    flag = checkpoints[_ZERO_SHOT.value]
    problems = preflight.file_problems(f'--{flag.name}', flag.value)
  else:
    problems = (preflight.run_problems('--checkpoint', _CHECKPOINT.value)
                if _CHECKPOINT.value else [])
    if _WEIGHTS.value:
      problems += preflight.released_problems('--weights_folder', _WEIGHTS.value)
    problems += [p for flag in checkpoints.values() if flag.value
                 for p in preflight.file_problems(f'--{flag.name}', flag.value)]
  return problems + preflight.eval_problems(
      config, depth=_ZERO_SHOT.value != 'reloc3r', pose=_ZERO_SHOT.value != 'dav2',
      hamlyn_root=_HAMLYN.value, stereomis_root=_STEREOMIS.value)


if __name__ == '__main__':
  cli.run(main)
