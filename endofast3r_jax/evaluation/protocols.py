"""The paper's evaluation protocols on top of a :class:`Predictor`.

* SCARED depth: the test split (551 frames) against ``config.data.gt_depths`` (key ``data``,
  in split order), :mod:`depth_metrics` (docs/evaluation.md).
* SCARED pose: trajectories 1 and 2 (``test_files_sequence{k}.txt``); line n predicts the pose
  of the pair (I_n, I_n+1), frame n+1 -> frame n, scored against ``gt_poses_sq{k}.npz`` with
  the 5-frame snippet ATE / RE (docs/evaluation.md).
* Hamlyn depth: the EndoDAC enumeration and crop (docs/data.md, Hamlyn), same metrics.
* StereoMIS pose: P3 frames 9,780-10,980, GT relative poses ``C_n^-1 C_n+1`` (mm) from the
  kinematics, the same snippet ATE plus the Sim(3) ATE-RMSE (docs/data.md, StereoMIS).

The datasets are read by :mod:`endofast3r_jax.data`; this module only predicts and scores.
* Synthetic: the same depth and pose protocols on the generated test split and GT.

Every protocol also scores the sanity baselines of :mod:`baselines` through the same code
(``result['baselines']``, unless ``with_baselines=False``) and, for depth, the method's
image-dependence figure (``pred_spread``, ``gt_spread``, ``spread_ratio``).

A predictor maps host float32 images in [0, 1] to the protocol's quantities; the model,
its weights and its preprocessing live in the predictor (see ``eval.py``).
"""

from __future__ import annotations

from concurrent import futures
import dataclasses
import os
import pathlib
import time
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from endofast3r_jax.data import hamlyn
from endofast3r_jax.data import images
from endofast3r_jax.data import scared
from endofast3r_jax.data import splits
from endofast3r_jax.data import stereomis
from endofast3r_jax.data import synthetic
from endofast3r_jax.evaluation import baselines
from endofast3r_jax.evaluation import depth_metrics
from endofast3r_jax.evaluation import exports
from endofast3r_jax.evaluation import pose_metrics

DepthFn = Callable[[np.ndarray], np.ndarray]
PoseFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclasses.dataclass(frozen=True)
class Predictor:
  """What a protocol needs from a model.

  Attributes:
    name: the method's name in tables.
    depth: [B, H, W, 3] images in [0, 1] -> [B, h, w] scaled disparity (1 / depth up to scale),
      or None for a pose-only model.
    pose: (frame_a [B, H, W, 3], frame_b [B, H, W, 3]) -> [B, 4, 4] pose mapping frame-b camera
      coordinates into frame-a coordinates (the reference's view1 = a, view2 = b), or None.
  """
  name: str
  depth: DepthFn | None = None
  pose: PoseFn | None = None


def _batched(items: Iterable[Any], size: int) -> Iterator[tuple[list[Any], int]]:
  """(batch, n): ``size`` items at a time, the last batch padded with its last item so that a
  jitted predictor compiles one shape; its first n are the real ones."""
  batch = []
  for item in items:
    batch.append(item)
    if len(batch) == size:
      yield batch, size
      batch = []
  if batch:
    yield batch + batch[-1:] * (size - len(batch)), len(batch)


# ------------------------------------------------------------------------------------ depth
def evaluate_depth_stream(predictor: Predictor, samples: Iterable[tuple[np.ndarray, np.ndarray]],
                          gt_stats: baselines.GroundTruthStats, *, batch_size: int,
                          min_depth: float, max_depth: float, with_baselines: bool = True,
                          export_dir: str | None = None, export_every: int = 50,
                          log: Callable[[str], None] = print) -> dict[str, Any]:
  """Depth metrics over ``(image [H, W, 3], gt [h, w])`` pairs, predicted ``batch_size`` at a time.

  ``gt_stats`` (:func:`baselines.ground_truth_stats` of the same ground truths) gives the
  image-blind baseline and the pixels of the spread. The method's metrics and spread are at the
  top level, each baseline's under ``baselines``. Every ``export_every``-th disparity is written
  as a colour map under ``export_dir``.
  """
  if predictor.depth is None:
    raise ValueError(f'{predictor.name} has no depth network')
  names = ('method', *(baselines.DEPTH_BASELINES if with_baselines else ()))
  accs = {name: depth_metrics.DepthAccumulator(min_depth=min_depth, max_depth=max_depth)
          for name in names}
  spreads = {name: baselines.SpreadAccumulator(gt_stats.always_valid) for name in names}
  gt_spread = baselines.SpreadAccumulator(gt_stats.always_valid)
  index = 0
  start = time.perf_counter()
  for batch, n in _batched(samples, batch_size):
    images = np.stack([image for image, _ in batch])
    disps = np.asarray(predictor.depth(images))[:n]
    for disp, (_, gt) in zip(disps, batch[:n]):
      for name in names:
        pred = (depth_metrics.resize_disparity(disp, *gt.shape) if name == 'method' else
                baselines.baseline_disparity(name, gt_stats, gt.shape))
        accs[name].add(pred, gt)
        spreads[name].add(pred)
      gt_spread.add(baselines.inverse_ground_truth(
          gt, depth_metrics.valid_mask(gt, min_depth, max_depth)))
      if export_dir and index % export_every == 0:
        exports.save_depth_png(os.path.join(export_dir, f'{index:06d}.png'), disp)
      index += 1
  results = {name: {**accs[name].summary(), **baselines.spread_summary(spreads[name], gt_spread)}
             for name in names}
  summary = results.pop('method')
  if with_baselines:
    summary['baselines'] = results
  log(f'  {index} frames in {time.perf_counter() - start:.1f} s; scale ratio median '
      f'{summary["ratio_median"]:.3f}, std {summary["ratio_std"]:.3f}; spread ratio '
      f'{summary["spread_ratio"]:.3f}')
  return summary


# ------------------------------------------------------------------------------------ pose
def predict_relative_poses(predictor: Predictor, pairs: Iterable[tuple[np.ndarray, np.ndarray]],
                           *, batch_size: int) -> np.ndarray:
  """[N, 4, 4] poses of consecutive-frame pairs ``(I_n, I_n+1)``: frame n+1 -> frame n."""
  if predictor.pose is None:
    raise ValueError(f'{predictor.name} has no pose network')
  out = []
  for batch, n in _batched(pairs, batch_size):
    a = np.stack([p[0] for p in batch])
    b = np.stack([p[1] for p in batch])
    out.append(np.asarray(predictor.pose(a, b), np.float64)[:n])
  return np.concatenate(out)


def _trajectory_summary(pred: np.ndarray, gt: np.ndarray, snippet_length: int) -> dict[str, Any]:
  res = pose_metrics.evaluate_relative_poses(pred, gt, snippet_length)
  summary = {k: res[k] for k in ('ate_mean', 'ate_std', 're_mean', 're_std', 'num_snippets')}
  summary['ate_rmse_sim3'] = pose_metrics.aligned_ate_rmse(pose_metrics.chain_poses(pred),
                                                           pose_metrics.chain_poses(gt))
  return summary


def score_trajectory(pred: np.ndarray, gt: np.ndarray, *, snippet_length: int = 5,
                     with_baselines: bool = True, export_dir: str | None = None,
                     name: str = 'trajectory', units: str = 'mm') -> dict[str, Any]:
  """Snippet ATE / RE and Sim(3) ATE-RMSE of relative poses; writes TUM files and a plot.

  The pose baselines, scored by the same code, go under ``baselines``.
  """
  summary = _trajectory_summary(pred, gt, snippet_length)
  if with_baselines:
    summary['baselines'] = {
        b: _trajectory_summary(baselines.baseline_poses(b, len(gt)), gt, snippet_length)
        for b in baselines.POSE_BASELINES}
  if export_dir:
    pred_c2w, gt_c2w = pose_metrics.chain_poses(pred), pose_metrics.chain_poses(gt)
    exports.write_tum(os.path.join(export_dir, f'{name}_pred.tum'), pred_c2w)
    exports.write_tum(os.path.join(export_dir, f'{name}_gt.tum'), gt_c2w)
    np.savez_compressed(os.path.join(export_dir, f'{name}_pred_poses.npz'),
                        data=pred.astype(np.float32))
    exports.plot_trajectory(os.path.join(export_dir, f'{name}.png'), pred_c2w, gt_c2w,
                            title=f'{name}: ATE {summary["ate_mean"]:.4f} ± '
                            f'{summary["ate_std"]:.4f}',
                            units=units)
  return summary


def format_pose(summary: dict[str, Any]) -> str:
  """One line of ATE / RE, then one per baseline."""
  lines = [f'ATE {summary["ate_mean"]:.4f} ± {summary["ate_std"]:.4f}  '
           f'RE {summary["re_mean"]:.4f} ± {summary["re_std"]:.4f}  '
           f'({summary["num_snippets"]} snippets)']
  lines += [f'  baseline {name}: ' + format_pose(res)
            for name, res in summary.get('baselines', {}).items()]
  return '\n'.join(lines)


def format_depth(summary: dict[str, Any]) -> str:
  """One line of the seven errors and the spread, then one per baseline."""
  lines = ['  '.join([f'{k} {summary[k]:.4f}' for k in depth_metrics.METRIC_NAMES]
                     + [f'{k} {summary[k]:.4f}' for k in ('spread_ratio',) if k in summary])]
  lines += [f'  baseline {name}: ' + format_depth(res)
            for name, res in summary.get('baselines', {}).items()]
  return '\n'.join(lines)


# ------------------------------------------------------------------------------------ datasets
def _prefetched(load: Callable[[int], Any], count: int, workers: int,
                window: int = 32) -> Iterator[Any]:
  """``load(0), load(1), ...`` in order, decoded by ``workers`` threads at most ``window`` ahead."""
  with futures.ThreadPoolExecutor(max(1, workers)) as pool:
    pending = [pool.submit(load, i) for i in range(min(window, count))]
    for i in range(count):
      result = pending[i].result()
      pending[i] = None
      if i + window < count:
        pending.append(pool.submit(load, i + window))
      yield result


def scared_like_dataset(config, split_file: str, frame_ids, *, depth_fn=None):
  """A :class:`ScaredDataset` over ``split_file`` (resolved in the config's split folder)."""
  path = splits.resolve(config.data, split_file)
  lines = splits.read_split(path)
  return scared.ScaredDataset(config.data.root, lines, frame_ids, config.data.height,
                              config.data.width, config.data.image_ext, depth_fn=depth_fn), path


def load_gt_depths(path: str, expected: int, split_path) -> np.ndarray:
  """``gt_depths.npz`` key ``data`` [N, H, W]; N must equal the split's line count."""
  if not path:
    raise ValueError('config.data.gt_depths is empty: export it with '
                     '`python -m endofast3r_jax.data.scared export-gt` and pass '
                     '--config.data.gt_depths=PATH')
  if not os.path.isfile(path):
    raise FileNotFoundError(f'config.data.gt_depths: {path} does not exist')
  with np.load(path) as f:
    if 'data' not in f:
      raise KeyError(f'{path}: no key "data" (keys: {list(f.keys())})')
    gt = f['data']
  if gt.ndim != 3 or gt.shape[0] != expected:
    raise ValueError(f'{path}: ground truth has shape {gt.shape}, expected {expected} maps '
                     f'for the {expected} lines of {split_path}')
  return gt


def _depth_protocol(predictor: Predictor, config, samples: Iterable[tuple[np.ndarray, np.ndarray]],
                    gts: Iterable[np.ndarray], *, with_baselines: bool, export_dir: str | None,
                    log: Callable[[str], None]) -> dict[str, Any]:
  """A first pass over the ground truths alone (``gts``), then the method and the baselines."""
  limits = {'min_depth': config.eval.min_depth, 'max_depth': config.eval.max_depth}
  stats = baselines.ground_truth_stats(gts, **limits)
  return evaluate_depth_stream(predictor, samples, stats, batch_size=config.eval.batch_size,
                               with_baselines=with_baselines, export_dir=export_dir, log=log,
                               **limits)


def scared_depth(predictor: Predictor, config, *, with_baselines: bool = True,
                 export_dir: str | None = None,
                 log: Callable[[str], None] = print) -> dict[str, Any]:
  """SCARED (or synthetic) depth on ``config.data.test_split`` against the exported GT.

  The GT comes from ``config.data.gt_depths`` when set, else from the dataset's own depth
  files (the synthetic set, or the SCARED scene-point tiffs).
  """
  depth_fn = None
  if not config.data.gt_depths:
    depth_fn = _native_depth_fn(config)
  ds, split_path = scared_like_dataset(config, config.data.test_split, (0,), depth_fn=depth_fn)
  log(f'depth: {len(ds)} frames of {split_path}')
  workers = config.data.num_workers
  if depth_fn is None:
    gt = load_gt_depths(config.data.gt_depths, len(ds), split_path)
    gts = iter(gt)
    samples = ((s['frames'][0], gt[i]) for i, s in
               enumerate(_prefetched(ds.load, len(ds), workers)))
  else:
    gts = _prefetched(lambda i: depth_fn(ds.lines[i]), len(ds), workers)
    samples = ((s['frames'][0], s['depth_gt']) for s in _prefetched(ds.load, len(ds), workers))
  return _depth_protocol(predictor, config, samples, gts, with_baselines=with_baselines,
                         export_dir=export_dir, log=log)


def _native_depth_fn(config):
  if config.data.dataset == 'synthetic':
    return synthetic.depth_fn(config.data.root)
  return scared.scene_points_depth_fn(config.data.root)


def relative_pose_pairs(config, split_file: str) -> tuple[Iterator[tuple[np.ndarray, np.ndarray]], int]:
  """Pairs (I_n, I_n+1) of each line of a trajectory split, and their count."""
  ds, _ = scared_like_dataset(config, split_file, (0, 1))
  loads = _prefetched(ds.load, len(ds), config.data.num_workers)
  return ((s['frames'][0], s['frames'][1]) for s in loads), len(ds)


def load_relative_poses(path) -> np.ndarray:
  """[N, 4, 4] relative poses of an npz with key ``data``."""
  with np.load(path) as f:
    if 'data' not in f:
      raise KeyError(f'{path}: no key "data" (keys: {list(f.keys())})')
    poses = f['data']
  if poses.ndim != 3 or poses.shape[1:] != (4, 4):
    raise ValueError(f'{path}: expected [N, 4, 4] relative poses, got {poses.shape}')
  return poses


def pose_sequences(config) -> tuple[int, ...]:
  """SCARED: ``config.eval.pose_sequences``; synthetic: every generated trajectory."""
  if config.data.dataset != 'synthetic':
    return tuple(config.eval.pose_sequences)
  found = sorted(int(p.stem[len('test_files_sequence'):])
                 for p in splits.split_dir(config.data).glob('test_files_sequence*.txt'))
  if not found:
    raise FileNotFoundError(f'no test_files_sequence*.txt in {splits.split_dir(config.data)}')
  return tuple(found)


def scared_pose(predictor: Predictor, config, sequence: int, *, with_baselines: bool = True,
                export_dir: str | None = None,
                log: Callable[[str], None] = print) -> dict[str, Any]:
  """Trajectory ``sequence`` of SCARED (1: dataset5/keyframe4, 2: dataset3/keyframe4) or of
  the synthetic set: ``test_files_sequence{k}.txt`` against ``gt_poses_sq{k}.npz``."""
  pairs, count = relative_pose_pairs(config, f'test_files_sequence{sequence}.txt')
  gt_path = splits.resolve(config.data, f'gt_poses_sq{sequence}.npz')
  gt = load_relative_poses(gt_path)
  if len(gt) != count:
    raise ValueError(f'{gt_path} has {len(gt)} poses for {count} lines of '
                     f'test_files_sequence{sequence}.txt')
  start = time.perf_counter()
  pred = predict_relative_poses(predictor, pairs, batch_size=config.eval.batch_size)
  log(f'pose: sequence {sequence}, {count} pairs in {time.perf_counter() - start:.1f} s')
  return score_trajectory(pred, gt, snippet_length=config.eval.snippet_length,
                          with_baselines=with_baselines, export_dir=export_dir,
                          name=f'{config.data.dataset}_sq{sequence}')


# ------------------------------------------------------------------------------------ Hamlyn
def hamlyn_depth(predictor: Predictor, config, *, with_baselines: bool = True,
                 export_dir: str | None = None,
                 log: Callable[[str], None] = print) -> dict[str, Any]:
  """Hamlyn zero-shot depth: EndoDAC's frames, crop and LANCZOS resize, frame-weighted mean
  (docs/data.md, Hamlyn)."""
  lines = hamlyn.enumerate_frames(config.data.root)
  data = hamlyn.HamlynDataset(config.data.root, lines, (0,), config.data.height,
                              config.data.width, resize=images.resize_lanczos)
  log(f'depth: {len(data)} Hamlyn frames under {config.data.root}')

  def load(i: int) -> tuple[np.ndarray, np.ndarray]:
    frames, size = data.frames(i)
    return frames[0], data.depth(i, size)

  workers = config.data.num_workers
  return _depth_protocol(predictor, config, _prefetched(load, len(data), workers),
                         _prefetched(data.depth, len(data), workers),
                         with_baselines=with_baselines, export_dir=export_dir, log=log)


# ------------------------------------------------------------------------------------ StereoMIS
def _consecutive_pairs(frames: Iterator[np.ndarray]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
  prev = next(frames)
  for frame in frames:
    yield prev, frame
    prev = frame


def stereomis_pose(predictor: Predictor, config, *, with_baselines: bool = True,
                   export_dir: str | None = None,
                   log: Callable[[str], None] = print) -> dict[str, Any]:
  """StereoMIS Table 3: snippet ATE of (frame n, frame n+1) pairs, plus the Sim(3) ATE-RMSE."""
  cfg = config.data.stereomis
  sequence_dir = pathlib.Path(config.data.root) / cfg.sequence
  gt = stereomis.relative_poses(stereomis.read_groundtruth(sequence_dir / 'groundtruth.txt'),
                                cfg.first_frame, cfg.last_frame)
  frames = stereomis.left_frames(sequence_dir, cfg.first_frame, cfg.last_frame,
                                 config.data.height, config.data.width)
  start = time.perf_counter()
  pred = predict_relative_poses(predictor, _consecutive_pairs(frames),
                                batch_size=config.eval.batch_size)
  log(f'pose: StereoMIS {cfg.sequence} frames {cfg.first_frame}-{cfg.last_frame}, '
      f'{len(pred)} pairs in {time.perf_counter() - start:.1f} s')
  res = score_trajectory(pred, gt, snippet_length=config.eval.snippet_length,
                         with_baselines=with_baselines, export_dir=export_dir,
                         name=f'stereomis_{cfg.sequence}')
  return {'sequence': cfg.sequence, **res}
