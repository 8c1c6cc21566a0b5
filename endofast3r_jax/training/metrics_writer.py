"""Scalars and images of a run: TensorBoard (tensorboardX), ``metrics.csv`` and PNG depth maps.

``<workdir>/metrics.csv`` is wide: one row per write, columns ``step``, ``split`` (train | val)
and one per metric name (new names extend the header). On resume the rows after the restored
step, written by the interrupted run after its last checkpoint, are dropped, so the file
reads as one uninterrupted run.
"""

from __future__ import annotations

from collections.abc import Mapping
import csv
import os

import matplotlib.image
import numpy as np

from endofast3r_jax.evaluation.exports import colorize_disparity

_FIXED = ('step', 'split')


class CsvWriter:
  """Appends rows to a wide CSV whose header grows when a new metric name appears."""

  def __init__(self, path: str, *, resume_step: int | None = None):
    self.path = path
    self.columns: list[str] = list(_FIXED)
    self.rows: list[dict[str, str]] = []
    if os.path.exists(path) and resume_step is not None:
      with open(path, newline='') as f:
        reader = csv.DictReader(f)
        self.columns = list(reader.fieldnames or _FIXED)
        self.rows = [r for r in reader if int(r['step']) <= resume_step]
    self._rewrite()

  def _rewrite(self) -> None:
    tmp = self.path + '.tmp'
    with open(tmp, 'w', newline='') as f:
      writer = csv.DictWriter(f, fieldnames=self.columns)
      writer.writeheader()
      writer.writerows(self.rows)
    os.replace(tmp, self.path)

  def write(self, step: int, split: str, scalars: Mapping[str, float]) -> None:
    row = {'step': str(step), 'split': split, **{k: f'{float(v):.8g}' for k, v in scalars.items()}}
    self.rows.append(row)
    new = [k for k in scalars if k not in self.columns]
    if new:
      self.columns.extend(sorted(new))
      self._rewrite()
      return
    with open(self.path, 'a', newline='') as f:
      csv.DictWriter(f, fieldnames=self.columns).writerow(row)


class MetricsWriter:
  """TensorBoard + CSV + PNG writer; only process 0 writes, the others are no-ops."""

  def __init__(self, workdir: str, *, tensorboard: bool = True, use_csv: bool = True,
               resume_step: int | None = None, active: bool = True):
    self.workdir = workdir
    self.active = active
    self.tb = None
    self.csv = None
    if not active:
      return
    os.makedirs(workdir, exist_ok=True)
    if tensorboard:
      from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
      self.tb = SummaryWriter(os.path.join(workdir, 'tensorboard'),
                              purge_step=None if resume_step is None else resume_step + 1)
    if use_csv:
      self.csv = CsvWriter(os.path.join(workdir, 'metrics.csv'), resume_step=resume_step)

  def scalars(self, step: int, scalars: Mapping[str, float], split: str = 'train') -> None:
    if not self.active:
      return
    if self.tb is not None:
      for name, value in scalars.items():
        self.tb.add_scalar(f'{split}/{name}', float(value), step)
    if self.csv is not None:
      self.csv.write(step, split, scalars)

  def depth_images(self, step: int, disparities: np.ndarray, images: np.ndarray | None = None,
                   max_images: int = 4) -> str | None:
    """Colour maps of ``disparities`` [B, H, W(, 1)] (over their input ``images`` [B, H, W, 3]
    in [0, 1] when given) to TensorBoard and ``<workdir>/images/step_<step>.png``."""
    if not self.active:
      return None
    tiles = []
    for i in range(min(max_images, disparities.shape[0])):
      tile = colorize_disparity(disparities[i])
      if images is not None:
        rgb = (np.clip(np.asarray(images[i]), 0.0, 1.0) * 255).astype(np.uint8)
        tile = np.concatenate([rgb, tile], axis=0)
      tiles.append(tile)
      if self.tb is not None:
        self.tb.add_image(f'depth/{i}', tile, step, dataformats='HWC')
    grid = np.concatenate(tiles, axis=1)
    out_dir = os.path.join(self.workdir, 'images')
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f'step_{step:07d}.png')
    matplotlib.image.imsave(path, grid)
    return path

  def flush(self) -> None:
    if self.tb is not None:
      self.tb.flush()

  def close(self) -> None:
    if self.tb is not None:
      self.tb.close()
