"""StereoMIS (Hayoz et al., IJCARS 2023) for zero-shot pose: sequence P3, frames 9,780–10,980.

Prepared layout (what robust-pose-estimator's ``preprocess_video_data.py`` writes, or the
``extract`` command below; docs/data.md)::

  <root>/P3/video_frames/{n:06d}l.png   left frames, n = 1-based video frame counter
  <root>/P3/groundtruth.txt             one TUM line per video frame: stamp tx ty tz qx qy qz qw
                                        (camera-to-world, metres, scalar-last quaternion)
  <root>/P3/StereoCalibration.ini       [StereoLeft] fc_x fc_y cc_x cc_y res_x res_y

Frame n ↔ line n of ``groundtruth.txt`` (pose index n − 1), as robust-pose-estimator indexes
them. Translations are converted to millimetres, like SCARED's. A split line ``P3 n l`` is the
pair (n, n + 1); its GT relative pose is C_n⁻¹·C_{n+1} (maps camera n+1 into camera n), the
convention of the synthetic set and of the pose network's (view1 = n, view2 = n + 1) output.

  python -m endofast3r_jax.data.stereomis extract --video P3/P3.mp4 --out ROOT/P3
  python -m endofast3r_jax.data.stereomis write-split --out test_files_p3.txt
  python -m endofast3r_jax.data.stereomis export-gt-poses --root ROOT --out gt_poses_p3.npz

``extract`` decodes the stacked stereo video (left = top half), resizes each left frame to
640×512 (resize then centre crop, as the reference preprocessing) and does not rectify.
"""

from __future__ import annotations

import argparse
import configparser
import os
import pathlib
from typing import Iterator, Sequence

import cv2
import numpy as np

from endofast3r_jax.data import images
from endofast3r_jax.data import splits as splits_lib
from endofast3r_jax.data import video as video_lib
from endofast3r_jax.data.errors import DataError
from endofast3r_jax.data.splits import SplitLine

SEQUENCE = 'P3'
FIRST, LAST = 9780, 10980  # the paper's P3 range, inclusive: 1,201 frames, 1,200 pairs
FRAME_SIZE = (512, 640)  # (H, W) after the reference preprocessing


def frame_path(root: str | os.PathLike[str], sequence: str, frame: int) -> pathlib.Path:
  return pathlib.Path(root) / sequence / 'video_frames' / f'{frame:06d}l.png'


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
  """Scalar-last unit quaternions [..., 4] (x, y, z, w) → rotation matrices [..., 3, 3]."""
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  x, y, z, w = np.moveaxis(q, -1, 0)
  return np.stack([
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def read_tum(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
  """A TUM trajectory ``stamp tx ty tz qx qy qz qw`` -> (stamps [N], camera-to-world [N, 4, 4]).

  Fields may be separated by spaces, tabs or commas; ``#`` lines are comments.
  """
  path = pathlib.Path(path)
  try:
    text = path.read_text()
  except OSError as e:
    raise DataError(f'{path}: cannot read trajectory: {e}') from e
  rows = []
  for no, line in enumerate(text.splitlines(), start=1):
    if not line.strip() or line.lstrip().startswith('#'):
      continue
    fields = line.replace(',', ' ').split()
    try:
      values = [float(v) for v in fields]
    except ValueError:
      raise DataError(f'{path}:{no}: not numbers: {line.strip()!r}') from None
    if len(values) != 8:
      raise DataError(f'{path}:{no}: expected "stamp tx ty tz qx qy qz qw", got {len(values)} '
                      f'fields')
    rows.append(values)
  if not rows:
    raise DataError(f'{path}: no poses')
  data = np.array(rows)
  poses = np.tile(np.eye(4), (len(data), 1, 1))
  poses[:, :3, :3] = quaternion_to_matrix(data[:, 4:8])
  poses[:, :3, 3] = data[:, 1:4]
  return data[:, 0], poses


def read_groundtruth(path: str | os.PathLike[str]) -> np.ndarray:
  """Camera-to-world poses [N, 4, 4] float64 in mm, in file order (row i = frame i + 1)."""
  poses = read_tum(path)[1]
  poses[:, :3, 3] *= 1000.0
  return poses


def relative_poses(cam_to_world: np.ndarray, first: int = FIRST, last: int = LAST) -> np.ndarray:
  """G_n = C_n⁻¹·C_{n+1} for 1-based frames n = first … last − 1, [last − first, 4, 4]."""
  if last > len(cam_to_world):
    raise DataError(f'groundtruth has {len(cam_to_world)} poses, frame {last} needs more')
  c = cam_to_world[first - 1:last]
  return np.linalg.inv(c[:-1]) @ c[1:]


def read_left_intrinsics(path: str | os.PathLike[str]) -> tuple[np.ndarray, tuple[int, int]]:
  """(K [3, 3] in px, native (H, W)) of ``[StereoLeft]`` in StereoCalibration.ini."""
  parser = configparser.ConfigParser()
  if not parser.read(path):
    raise DataError(f'{path}: calibration file not found')
  try:
    left = parser['StereoLeft']
    k = np.array([[float(left['fc_x']), 0, float(left['cc_x'])],
                  [0, float(left['fc_y']), float(left['cc_y'])], [0, 0, 1]])
    return k, (int(float(left['res_y'])), int(float(left['res_x'])))
  except (KeyError, ValueError) as e:
    raise DataError(f'{path}: [StereoLeft] lacks or mangles {e}') from e


def prepared_intrinsics(k: np.ndarray, native: tuple[int, int]) -> np.ndarray:
  """K after the resize-then-centre-crop to 640×512 (docs/data.md), unrectified."""
  scale = FRAME_SIZE[1] / native[1]
  k = k.copy()
  k[:2] *= scale
  k[1, 2] -= (native[0] * scale - FRAME_SIZE[0]) / 2
  return k


class StereoMISDataset:
  """Samples ``frames`` [F, H, W, 3], ``K``/``K_inv`` and optional ``pose_gt`` [F, 4, 4]."""

  def __init__(self, root: str | os.PathLike[str], lines: Sequence[SplitLine],
               frame_ids: Sequence[int], height: int, width: int, with_pose: bool = False):
    self.root = pathlib.Path(root)
    self.lines = list(lines)
    self.frame_ids = tuple(frame_ids)
    self.height, self.width = int(height), int(width)
    self.with_pose = with_pose
    self._cache: dict[str, object] = {}

  def __len__(self) -> int:
    return len(self.lines)

  def _sequence(self, sequence: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    if sequence not in self._cache:
      k, native = read_left_intrinsics(self.root / sequence / 'StereoCalibration.ini')
      k = prepared_intrinsics(k, native)
      k[0] *= self.width / FRAME_SIZE[1]
      k[1] *= self.height / FRAME_SIZE[0]
      poses = (read_groundtruth(self.root / sequence / 'groundtruth.txt')
               if self.with_pose else None)
      self._cache[sequence] = (k.astype(np.float32), np.linalg.inv(k).astype(np.float32), poses)
    return self._cache[sequence]

  def load(self, index: int) -> dict[str, np.ndarray]:
    line = self.lines[index]
    k, k_inv, poses = self._sequence(line.folder)
    frames = [images.load_frame(frame_path(self.root, line.folder, line.frame + f),
                                self.height, self.width, line.where, FRAME_SIZE)[0]
              for f in self.frame_ids]
    sample = {'frames': np.stack(frames), 'K': k.copy(), 'K_inv': k_inv.copy()}
    if poses is not None:
      needed = line.frame + max(self.frame_ids)
      if needed > len(poses) or line.frame + min(self.frame_ids) < 1:
        raise DataError(f'{self.root / line.folder / "groundtruth.txt"}: {len(poses)} poses, '
                        f'split line {line.where} needs frame {needed}')
      centre = poses[line.frame - 1]
      sample['pose_gt'] = np.stack([np.linalg.inv(poses[line.frame + f - 1]) @ centre
                                    for f in self.frame_ids]).astype(np.float32)
    return sample


def _prepared_left(bgr: np.ndarray) -> np.ndarray:
  """The top (left) half of a stacked stereo frame, resized and centre-cropped to 640×512."""
  left = bgr[:bgr.shape[0] // 2]
  scale = FRAME_SIZE[1] / left.shape[1]
  left = cv2.resize(left, (FRAME_SIZE[1], round(left.shape[0] * scale)),
                    interpolation=cv2.INTER_AREA)
  top = (left.shape[0] - FRAME_SIZE[0]) // 2
  return left[top:top + FRAME_SIZE[0]]


def extract(video: str | os.PathLike[str], out: str | os.PathLike[str], first: int = FIRST,
            last: int = LAST) -> int:
  """Writes left frames ``first … last`` (1-based) of a stacked stereo video; returns the count."""
  out = pathlib.Path(out) / 'video_frames'
  out.mkdir(parents=True, exist_ok=True)
  for n, bgr in enumerate(video_lib.bgr_frames(video, first, last), start=first):
    cv2.imwrite(str(out / f'{n:06d}l.png'), _prepared_left(bgr))
  return last - first + 1


def left_frames(sequence_dir: pathlib.Path, first: int, last: int, height: int,
                width: int) -> Iterator[np.ndarray]:
  """Left frames ``first … last`` (1-based) as float32 RGB [height, width, 3] in [0, 1], from
  ``video_frames/NNNNNNl.png`` when extracted, else decoded from the stacked-stereo ``*.mp4``
  (left = top half, not prepared)."""
  extracted = sequence_dir / 'video_frames'
  if extracted.is_dir():
    rgb = (images.read_rgb(extracted / f'{n:06d}l.png') for n in range(first, last + 1))
  else:
    videos = sorted(sequence_dir.glob('*.mp4'))
    if not videos:
      raise DataError(f'{sequence_dir}: neither video_frames/ nor an .mp4 video')
    rgb = (video_lib.to_rgb(bgr[:bgr.shape[0] // 2])
           for bgr in video_lib.bgr_frames(videos[0], first, last))
  return (images.resize(image, height, width) for image in rgb)


def main(argv: Sequence[str] | None = None) -> None:
  parser = argparse.ArgumentParser(prog='python -m endofast3r_jax.data.stereomis',
                                   description=__doc__.split('\n\n')[0])
  sub = parser.add_subparsers(dest='command', required=True)
  ext = sub.add_parser('extract', help='decode the left frames of a stacked stereo mp4')
  ext.add_argument('--video', required=True)
  ext.add_argument('--out', required=True, help='the sequence folder, e.g. ROOT/P3')
  split = sub.add_parser('write-split', help='write the pair lines "P3 n l"')
  split.add_argument('--out', default='test_files_p3.txt')
  gt = sub.add_parser('export-gt-poses', help='write GT relative poses (key "data")')
  gt.add_argument('--root', required=True)
  gt.add_argument('--out', default='gt_poses_p3.npz')
  for p in (ext, split, gt):
    p.add_argument('--sequence', default=SEQUENCE)
    p.add_argument('--first', type=int, default=FIRST)
    p.add_argument('--last', type=int, default=LAST)
  args = parser.parse_args(argv)
  if args.command == 'extract':
    print(f'wrote {extract(args.video, args.out, args.first, args.last)} frames to {args.out}')
  elif args.command == 'write-split':
    splits_lib.write_split(args.out, [(args.sequence, n, 'l') for n in range(args.first, args.last)])
    print(f'wrote {args.out}: {args.last - args.first} pairs')
  else:
    poses = read_groundtruth(pathlib.Path(args.root) / args.sequence / 'groundtruth.txt')
    rel = relative_poses(poses, args.first, args.last).astype(np.float32)
    np.savez(args.out, data=rel)
    print(f'wrote {args.out}: data float32 {rel.shape}')


if __name__ == '__main__':
  main()
