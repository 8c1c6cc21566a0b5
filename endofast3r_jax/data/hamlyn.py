"""Hamlyn, the rectified release of Endo-Depth-and-Motion (docs/data.md), for zero-shot depth.

Layout::

  <root>/rectifiedXX/image01/{i:010d}.jpg   left RGB, 0-based frame index
  <root>/rectifiedXX/image02/{i:010d}.jpg   right RGB
  <root>/rectifiedXX/depth01/{i:010d}.png   left GT depth, uint16, mm (Libelas stereo, 0 = none)
  <root>/rectifiedXX/depth02/{i:010d}.png   right GT depth
  <root>/calibration/XX/intrinsics.txt      3×3 K (px) of the rectified camera

No split file exists upstream. The frame set is EndoDAC's "all valid files": every
``rectifiedXX`` folder sorted by name, and in it every ``image01`` frame, sorted, whose right
image and both depth maps exist. ``write-split`` stores it in the project's SCARED-style line
format ``rectifiedXX <frame> l``::

  python -m endofast3r_jax.data.hamlyn write-split --root R --out hamlyn_test_files.txt

Loading follows the EndoDAC protocol: sequences numbered above 13 are cropped to columns
180:590 (image and GT alike); the image is resized to the network size without keeping the
aspect ratio; the GT stays at its native (cropped) size.
"""

from __future__ import annotations

import argparse
import os
import pathlib
from typing import Sequence

import numpy as np

from endofast3r_jax.data import images
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.data.splits import SplitLine

CROP_COLUMNS = (180, 590)  # EndoDAC's PIL box (180, 0, 590, 288) for sequences > 13
CROP_FROM_SEQUENCE = 14


def sequence_number(folder: str) -> int:
  """The two-digit sequence number at the end of ``rectifiedXX``."""
  try:
    return int(folder.rstrip('/')[-2:])
  except ValueError:
    raise DataError(f'{folder}: not a rectifiedXX sequence folder') from None


def enumerate_frames(root: str | os.PathLike[str]) -> list[SplitLine]:
  """EndoDAC's frame set: every left frame with its right image and both depth maps."""
  root = pathlib.Path(root)
  if not root.is_dir():
    raise DataError(f'Hamlyn root {root} is not a folder')
  lines = []
  for seq in sorted(p for p in root.iterdir() if (p / 'image01').is_dir()):
    for image in sorted((seq / 'image01').glob('*.jpg')):
      stem = image.stem
      if all(f.is_file() for f in (seq / 'image02' / f'{stem}.jpg', seq / 'depth01' / f'{stem}.png',
                                    seq / 'depth02' / f'{stem}.png')):
        lines.append(SplitLine(seq.name, int(stem), 'l'))
  if not lines:
    raise DataError(f'{root}: no rectifiedXX/image01/*.jpg frames with depth found')
  return lines


def read_intrinsics(path: str | os.PathLike[str]) -> np.ndarray:
  """The 3×3 matrix of ``calibration/XX/intrinsics.txt`` (three lines of three numbers)."""
  path = pathlib.Path(path)
  try:
    k = np.array([[float(v) for v in row.split()] for row in path.read_text().split('\n')
                  if row.strip()])
  except (OSError, ValueError) as e:
    raise DataError(f'{path}: cannot read a 3x3 intrinsics matrix: {e}') from e
  if k.shape != (3, 3):
    raise DataError(f'{path}: expected a 3x3 intrinsics matrix, got shape {k.shape}')
  return k


def _crop(array: np.ndarray, folder: str, path: pathlib.Path, where: str) -> np.ndarray:
  if sequence_number(folder) < CROP_FROM_SEQUENCE:
    return array
  left, right = CROP_COLUMNS
  if array.shape[1] < right:
    raise DataError(f'{path}: {array.shape[1]} columns, fewer than the crop {left}:{right} '
                    f'(split line {where})')
  return array[:, left:right]


def _cropped_size(folder: str, size: tuple[int, int]) -> tuple[int, int]:
  if sequence_number(folder) < CROP_FROM_SEQUENCE:
    return size
  return size[0], CROP_COLUMNS[1] - CROP_COLUMNS[0]


class HamlynDataset:
  """Samples ``frames`` [F, H, W, 3], ``K``/``K_inv`` (per sequence) and ``depth_gt`` [h, w].

  ``resize`` maps a cropped frame to the network size (:func:`images.resize_lanczos` for
  EndoDAC's evaluation).
  """

  def __init__(self, root: str | os.PathLike[str], lines: Sequence[SplitLine],
               frame_ids: Sequence[int], height: int, width: int, with_depth: bool = False,
               resize: images.Resize = images.resize):
    self.root = pathlib.Path(root)
    self.lines = list(lines)
    self.frame_ids = tuple(frame_ids)
    self.height, self.width = int(height), int(width)
    self.with_depth = with_depth
    self.resize = resize
    self._k: dict[tuple[str, tuple[int, int]], tuple[np.ndarray, np.ndarray]] = {}

  def __len__(self) -> int:
    return len(self.lines)

  def group_key(self, index: int) -> str:
    """GT sizes differ between sequences, so evaluation batches never cross one."""
    return self.lines[index].folder

  def intrinsics(self, folder: str, native: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """K at the network size from the sequence's calibration (cx shifted by the crop)."""
    key = (folder, native)
    if key not in self._k:
      k = read_intrinsics(self.root / 'calibration' / f'{sequence_number(folder):02d}'
                          / 'intrinsics.txt')
      if sequence_number(folder) >= CROP_FROM_SEQUENCE:
        k[0, 2] -= CROP_COLUMNS[0]
      k[0] *= self.width / native[1]
      k[1] *= self.height / native[0]
      self._k[key] = (k.astype(np.float32), np.linalg.inv(k).astype(np.float32))
    return self._k[key]

  def frames(self, index: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The line's frames [F, height, width, 3], cropped and resized, and their native (h, w)."""
    line = self.lines[index]
    frames, size = [], None
    for offset in self.frame_ids:
      path = self.root / line.folder / 'image01' / f'{line.frame + offset:010d}.jpg'
      image = images.read_rgb(path, line.where)
      if size is not None and image.shape[:2] != size:
        raise DataError(f'{path}: image is {image.shape[0]}x{image.shape[1]}, the sample\'s '
                        f'first frame is {size[0]}x{size[1]} (split line {line.where})')
      size = image.shape[:2]
      frames.append(self.resize(_crop(image, line.folder, path, line.where), self.height,
                                self.width))
    return np.stack(frames), size

  def depth(self, index: int, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """The line's GT depth [h, w] in mm, cropped like its image; ``image_size``, when given,
    is the native size the map must have."""
    line = self.lines[index]
    path = self.root / line.folder / 'depth01' / f'{line.frame:010d}.png'
    depth = images.read_uint16_depth(path, 1.0, line.where)
    if image_size is not None and depth.shape != image_size:
      raise DataError(f'{path}: depth is {depth.shape}, its image {image_size} '
                      f'(split line {line.where})')
    return _crop(depth, line.folder, path, line.where)

  def load(self, index: int) -> dict[str, np.ndarray]:
    folder = self.lines[index].folder
    frames, size = self.frames(index)
    k, k_inv = self.intrinsics(folder, _cropped_size(folder, size))
    sample = {'frames': frames, 'K': k.copy(), 'K_inv': k_inv.copy()}
    if self.with_depth:
      sample['depth_gt'] = self.depth(index, size)
    return sample


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(prog='python -m endofast3r_jax.data.hamlyn',
                                   description=__doc__.split('\n\n')[0])
  sub = parser.add_subparsers(dest='command', required=True)
  split = sub.add_parser('write-split', help="write EndoDAC's frame set as a split file")
  split.add_argument('--root', required=True)
  split.add_argument('--out', default='hamlyn_test_files.txt')
  args = parser.parse_args(argv)
  lines = enumerate_frames(args.root)
  splits_lib.write_split(args.out, [(l.folder, l.frame, l.side) for l in lines])
  print(f'wrote {args.out}: {len(lines)} frames')


if __name__ == '__main__':
  main()
