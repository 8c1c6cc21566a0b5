"""Results in the paper's Table 1 columns (markdown) and as JSON.

A *row* is a flat dict: ``dataset``, ``method`` and any of the column keys below. Missing
values print as ``-``, as in the paper. ``delta`` is δ < 1.25 (a1). The sanity baselines of
:mod:`baselines` are rows of their own (``baseline: ...``) next to the method; rows with a
``spread_ratio`` also go to an image-dependence block, rows with an ``ate`` to a trajectory
block.
"""

from __future__ import annotations

import json
import os
from typing import Any, Sequence

import numpy as np

# (key, header, format) in Table 1 order; Total/Train are depth-module parameters in millions,
# Speed is the depth module's latency per frame in ms.
COLUMNS = (
    ('abs_rel', 'AbsRel↓', '{:.3f}'),
    ('sq_rel', 'SqRel↓', '{:.3f}'),
    ('rmse', 'RMSE↓', '{:.3f}'),
    ('delta', 'δ↑', '{:.3f}'),
    ('ate_t1', 'ATE-T1↓', '{:.4f}'),
    ('ate_t2', 'ATE-T2↓', '{:.4f}'),
    ('total_m', 'Total', '{:.2f}'),
    ('train_m', 'Train', '{:.2f}'),
    ('speed_ms', 'Speed', '{:.1f}'),
)

# Table 1 and Table 3 of the paper, for side-by-side comparison (``--published``). The paper's
# δ for its own SCARED row (0.998) equals the released weights' δ2, not δ1 (0.979).
PUBLISHED = (
    {'dataset': 'SCARED', 'method': 'Zero-Shot DA V2 (paper)', 'abs_rel': 0.091,
     'sq_rel': 1.056, 'rmse': 7.601, 'delta': 0.916},
    {'dataset': 'SCARED', 'method': 'Zero-Shot Reloc3r (paper)', 'ate_t1': 0.0938,
     'ate_t2': 0.0735},
    {'dataset': 'SCARED', 'method': 'DARES (paper)', 'abs_rel': 0.052, 'sq_rel': 0.356,
     'rmse': 4.483, 'delta': 0.980, 'ate_t1': 0.0752, 'ate_t2': 0.0498, 'total_m': 24.9,
     'train_m': 2.88, 'speed_ms': 15.6},
    {'dataset': 'SCARED', 'method': 'Endo-FASt3r (paper)', 'abs_rel': 0.051, 'sq_rel': 0.354,
     'rmse': 4.480, 'delta': 0.998, 'ate_t1': 0.0702, 'ate_t2': 0.0438, 'total_m': 24.9,
     'train_m': 2.93, 'speed_ms': 19.1},
    {'dataset': 'Hamlyn', 'method': 'Endo-FASt3r (paper)', 'abs_rel': 0.166, 'sq_rel': 4.529,
     'rmse': 13.718, 'delta': 0.778, 'total_m': 24.9, 'train_m': 2.93, 'speed_ms': 19.1},
    {'dataset': 'StereoMIS', 'method': 'DARES (paper, Table 3)', 'ate': 0.0715},
    {'dataset': 'StereoMIS', 'method': 'Endo-FASt3r (paper, Table 3)', 'ate': 0.0664},
)


DEPTH_BASELINE_LABELS = {
    'constant': 'baseline: constant depth',
    'mean_gt_inverse_depth': 'baseline: mean GT inverse depth (image-blind)',
}
POSE_BASELINE_LABELS = {
    'identity': 'baseline: identity pose',
    'constant_forward': 'baseline: constant forward motion',
}
SPREAD_KEYS = ('pred_spread', 'gt_spread', 'spread_ratio')


def _cell(row: dict[str, Any], key: str, fmt: str) -> str:
  value = row.get(key)
  if value is None or (isinstance(value, float) and not np.isfinite(value)):
    return '-'
  return fmt.format(value)


def table1_markdown(rows: Sequence[dict[str, Any]]) -> str:
  """Markdown table with the columns of Table 1; StereoMIS rows go to a Table 3 block."""
  main = [r for r in rows if 'ate' not in r]
  header = ['Dataset', 'Method'] + [h for _, h, _ in COLUMNS]
  lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
  for r in main:
    cells = [r.get('dataset', ''), r.get('method', '')]
    cells += [_cell(r, key, fmt) for key, _, fmt in COLUMNS]
    lines.append('| ' + ' | '.join(cells) + ' |')
  spread = [r for r in rows if 'spread_ratio' in r]
  if spread:
    lines += ['', '| Dataset | Method | Spread (pred) | Spread (GT) | Spread ratio |',
              '|---|---|---|---|---|']
    for r in spread:
      cells = [r.get('dataset', ''), r.get('method', '')]
      cells += [_cell(r, key, '{:.3f}') for key in SPREAD_KEYS]
      lines.append('| ' + ' | '.join(cells) + ' |')
  traj = [r for r in rows if 'ate' in r]
  if traj:
    lines += ['', '| Dataset | Method | ATE↓ | ATE std | RE | ATE-RMSE Sim(3) |',
              '|---|---|---|---|---|---|']
    for r in traj:
      lines.append(f"| {r.get('dataset', '')} | {r.get('method', '')} | "
                   f"{_cell(r, 'ate', '{:.4f}')} | {_cell(r, 'ate_std', '{:.4f}')} | "
                   f"{_cell(r, 're', '{:.4f}')} | {_cell(r, 'ate_rmse_sim3', '{:.3f}')} |")
  return '\n'.join(lines) + '\n'


def _depth_cells(res: dict[str, Any]) -> dict[str, Any]:
  cells = {k: res.get(k) for k in ('abs_rel', 'sq_rel', 'rmse')}
  cells['delta'] = res.get('a1')
  cells.update({k: res[k] for k in SPREAD_KEYS if k in res})
  return cells


def _ate_cells(sequences: dict[str, Any], baseline: str | None = None) -> dict[str, float]:
  """ATE-T1 / ATE-T2 of trajectories '1' and '2' (of a baseline, when named)."""
  cells = {}
  for seq, column in (('1', 'ate_t1'), ('2', 'ate_t2')):
    res = sequences.get(seq)
    if res is not None and baseline is not None:
      res = res.get('baselines', {}).get(baseline)
    if res is not None:
      cells[column] = res['ate_mean']
  return cells


def _trajectory_cells(res: dict[str, Any]) -> dict[str, Any]:
  return {'ate': res['ate_mean'], 'ate_std': res['ate_std'], 're': res['re_mean'],
          'ate_rmse_sim3': res.get('ate_rmse_sim3')}


def rows_from_results(results: dict[str, Any], method: str) -> list[dict[str, Any]]:
  """Table rows from ``eval.py``'s nested results, each method row followed by its baselines.

  ``results['depth'][dataset]`` holds depth metrics, ``results['pose'][dataset][sequence]``
  snippet-ATE results, either with the baselines' results under ``baselines``; ``total_m``,
  ``train_m`` and ``speed_ms`` go on every depth row of the method. Trajectories '1' and '2'
  (SCARED's, or the synthetic set's) fill ATE-T1 / ATE-T2; every trajectory also gets rows of
  its own (mean, std, RE, Sim(3) ATE-RMSE).
  """
  depth = results.get('depth', {})
  pose = results.get('pose', {})
  common = {k: results[k] for k in ('total_m', 'train_m', 'speed_ms') if k in results}
  rows = []
  numbered = [d for d, sequences in pose.items() if {'1', '2'} & set(sequences)]
  for dataset in dict.fromkeys([*depth, *numbered]):
    sequences = pose.get(dataset, {})
    row = {'dataset': dataset, 'method': method}
    if dataset in depth:
      row.update(_depth_cells(depth[dataset]), **common)
    rows.append({**row, **_ate_cells(sequences)})
    for name, res in depth.get(dataset, {}).get('baselines', {}).items():
      rows.append({'dataset': dataset, 'method': DEPTH_BASELINE_LABELS[name], **_depth_cells(res)})
    for name, label in POSE_BASELINE_LABELS.items():
      cells = _ate_cells(sequences, name)
      if cells:
        rows.append({'dataset': dataset, 'method': label, **cells})
  for dataset, sequences in pose.items():
    for seq, res in sequences.items():
      rows.append({'dataset': f'{dataset} {seq}', 'method': method, **_trajectory_cells(res)})
      for name, base in res.get('baselines', {}).items():
        rows.append({'dataset': f'{dataset} {seq}', 'method': POSE_BASELINE_LABELS[name],
                     **_trajectory_cells(base)})
  return rows


def group_by_dataset(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
  """``rows`` reordered so that each dataset's rows are together, in first-appearance order."""
  order = {d: i for i, d in enumerate(dict.fromkeys(r.get('dataset', '') for r in rows))}
  return sorted(rows, key=lambda r: order[r.get('dataset', '')])


def _jsonable(x: Any) -> Any:
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return x.tolist()
  if isinstance(x, np.generic):
    return x.item()
  return x


def write_json(path: str, payload: dict[str, Any]) -> None:
  """Writes ``payload`` (numpy values converted) as indented JSON."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, 'w', encoding='utf-8') as f:
    json.dump(_jsonable(payload), f, indent=2, sort_keys=True)
    f.write('\n')
