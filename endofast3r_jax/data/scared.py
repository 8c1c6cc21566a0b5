"""SCARED (EndoVis 2019) in the AF-SfMLearner layout, and its ground-truth depth export.

Layout (docs/data.md)::

  <root>/datasetN/keyframeM/image_02/data/{n:010d}.png                      left frames, 1-based
  <root>/datasetN/keyframeM/image_02/data/groundtruth/scene_points{n-1:06d}.tiff   XYZ, mm

A split line ``datasetN/keyframeM n l`` is one sample: frames ``n + f`` for f in
``config.data.frame_ids``, each resized to the network size, and the shared intrinsics.

Ground-truth export, as AF-SfMLearner's ``export_gt_depth.py`` (docs/data.md)::

  python -m endofast3r_jax.data.scared export-gt --data_path D --split endovis --out gt_depths.npz
"""

from __future__ import annotations

import argparse
import os
import pathlib
from typing import Callable, Sequence

import cv2
import numpy as np

from endofast3r_jax.data import images
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.data.splits import SplitLine

# Normalised SCARED intrinsics, shared by every sequence (docs/data.md).
NORMALISED_K = np.array([[0.82, 0.0, 0.5], [0.0, 1.02, 0.5], [0.0, 0.0, 1.0]])
SIDE_FOLDERS = {'l': 'image_02', 'r': 'image_03'}
# The scene-point tiffs stack the left view over the right one; the left is rows 0:1024.
GT_ROWS = 1024

DepthFn = Callable[[SplitLine], np.ndarray]
PoseFn = Callable[[SplitLine, Sequence[int]], np.ndarray]


def intrinsics(height: int, width: int,
               normalised: np.ndarray = NORMALISED_K) -> tuple[np.ndarray, np.ndarray]:
  """(K, K_inv), float32 [3, 3]: row 0 of the normalised K times ``width``, row 1 times ``height``.

  At 256×320 this gives fx 262.4, fy 261.12, cx 160, cy 128.
  """
  k = np.array(normalised, np.float64).copy()
  k[0] *= width
  k[1] *= height
  return k.astype(np.float32), np.linalg.inv(k).astype(np.float32)


def image_path(root: str | os.PathLike[str], folder: str, frame: int, side: str = 'l',
               ext: str = '.png') -> pathlib.Path:
  """``<root>/<folder>/image_0{2,3}/data/{frame:010d}<ext>``."""
  return pathlib.Path(root) / folder / SIDE_FOLDERS[side] / 'data' / f'{frame:010d}{ext}'


def scene_points_path(root: str | os.PathLike[str], folder: str, frame: int) -> pathlib.Path:
  """The GT tiff of PNG frame ``frame``: tiffs are 0-based, PNGs 1-based (hence ``frame - 1``)."""
  return (pathlib.Path(root) / folder / 'image_02' / 'data' / 'groundtruth'
          / f'scene_points{frame - 1:06d}.tiff')


def read_scene_points_depth(path: str | os.PathLike[str], where: str = '') -> np.ndarray:
  """Z (depth along the optical axis, mm) of a SCARED scene-point tiff, float32 [≤1024, W].

  As the reference: ``cv2.imread(path, 3)`` (colour + any depth, channels reversed to BGR),
  channel 0 (the file's third channel, Z), rows 0:1024 (the left view).
  """
  path = os.fspath(path)
  context = f' (split line {where})' if where else ''
  if not os.path.isfile(path):
    raise DataError(f'{path}: ground-truth scene-point file not found{context}')
  points = cv2.imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
  if points is None or points.ndim != 3 or points.shape[2] != 3:
    raise DataError(f'{path}: cannot decode a 3-channel scene-point tiff{context}')
  return points[:GT_ROWS, :, 0].astype(np.float32)


class ScaredDataset:
  """Samples of a split in the SCARED layout (also the synthetic set's layout).

  ``load(i)`` returns ``frames`` [F, H, W, 3] float32 in [0, 1] in ``frame_ids`` order, ``K`` and
  ``K_inv`` [3, 3], and ``depth_gt`` [h, w] / ``pose_gt`` [F, 4, 4] when ``depth_fn`` /
  ``pose_fn`` are given. Every frame of a sample must have the same size as its first frame
  and the aspect ratio of ``height × width``; any bad file raises ``DataError`` naming the file
  and the split line.
  """

  def __init__(self, root: str | os.PathLike[str], lines: Sequence[SplitLine],
               frame_ids: Sequence[int], height: int, width: int, image_ext: str = '.png',
               normalised_k: np.ndarray = NORMALISED_K, depth_fn: DepthFn | None = None,
               pose_fn: PoseFn | None = None):
    self.root = pathlib.Path(root)
    self.lines = list(lines)
    self.frame_ids = tuple(int(f) for f in frame_ids)
    self.height, self.width = int(height), int(width)
    self.image_ext = image_ext
    self.K, self.K_inv = intrinsics(self.height, self.width, normalised_k)
    self.depth_fn = depth_fn
    self.pose_fn = pose_fn

  def __len__(self) -> int:
    return len(self.lines)

  def frame_path(self, line: SplitLine, offset: int) -> pathlib.Path:
    return image_path(self.root, line.folder, line.frame + offset, line.side, self.image_ext)

  def load(self, index: int) -> dict[str, np.ndarray]:
    line = self.lines[index]
    frames, size = [], None
    for offset in self.frame_ids:
      path = self.frame_path(line, offset)
      frame, size = images.load_frame(path, self.height, self.width, line.where, size)
      frames.append(frame)
    sample = {'frames': np.stack(frames), 'K': self.K.copy(), 'K_inv': self.K_inv.copy()}
    if self.depth_fn is not None:
      sample['depth_gt'] = self.depth_fn(line)
    if self.pose_fn is not None:
      sample['pose_gt'] = self.pose_fn(line, self.frame_ids)
    return sample


def scene_points_depth_fn(root: str | os.PathLike[str]) -> DepthFn:
  """A ``depth_fn`` reading the SCARED scene-point tiff of each line's frame."""
  def depth(line: SplitLine) -> np.ndarray:
    return read_scene_points_depth(scene_points_path(root, line.folder, line.frame), line.where)
  return depth


def export_gt_depths(data_path: str | os.PathLike[str], split_file: str | os.PathLike[str],
                     out: str | os.PathLike[str]) -> tuple[int, ...]:
  """Writes ``np.savez_compressed(out, data=float32 [N, 1024, 1280])`` in split order.

  The side column is ignored and ``image_02`` is always read, as the reference does.
  Returns the shape written.
  """
  lines = splits_lib.read_split(split_file)
  depths = []
  for line in lines:
    depth = read_scene_points_depth(scene_points_path(data_path, line.folder, line.frame),
                                    line.where)
    if depths and depth.shape != depths[0].shape:
      raise DataError(f'{scene_points_path(data_path, line.folder, line.frame)}: depth is '
                      f'{depth.shape}, the first line\'s is {depths[0].shape} '
                      f'(split line {line.where})')
    depths.append(depth)
  data = np.stack(depths)
  out = pathlib.Path(out)
  out.parent.mkdir(parents=True, exist_ok=True)
  np.savez_compressed(out, data=data)
  return data.shape


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(prog='python -m endofast3r_jax.data.scared',
                                   description=__doc__.split('\n\n')[0])
  sub = parser.add_subparsers(dest='command', required=True)
  export = sub.add_parser('export-gt', help='write gt_depths.npz for a split (key "data")')
  export.add_argument('--data_path', required=True, help='SCARED root in the layout above')
  export.add_argument('--split', default='endovis',
                      help='shipped split folder name, or a folder holding <split_file>')
  export.add_argument('--split_file', default='test_files.txt')
  export.add_argument('--out', default='gt_depths.npz')
  args = parser.parse_args(argv)
  folder = pathlib.Path(args.split)
  if not folder.is_dir():
    folder = splits_lib.SHIPPED_SPLITS / args.split
  shape = export_gt_depths(args.data_path, folder / args.split_file, args.out)
  print(f'wrote {args.out}: data float32 {shape}')


if __name__ == '__main__':
  main()
