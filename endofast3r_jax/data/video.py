"""Frames of a video (the one place that opens a ``cv2.VideoCapture``) or of an image folder."""

from __future__ import annotations

import itertools
import os
import pathlib
from typing import Iterator

import cv2
import numpy as np

from endofast3r_jax.data import images
from endofast3r_jax.data.errors import DataError

IMAGE_EXTS = ('.png', '.jpg', '.jpeg', '.bmp', '.tif', '.tiff')


def bgr_frames(path: str | os.PathLike[str], first: int = 1,
               last: int | None = None) -> Iterator[np.ndarray]:
  """BGR uint8 frames ``first … last`` (1-based, inclusive; ``last=None``: to the end).

  Frames before ``first`` are skipped without decoding; a video that ends before ``last``
  (or before ``first``) raises.
  """
  capture = cv2.VideoCapture(os.fspath(path))
  if not capture.isOpened():
    raise DataError(f'{path}: OpenCV cannot open it as a video')
  try:
    for n in itertools.count(1):
      if last is not None and n > last:
        return
      ok, bgr = capture.read() if n >= first else (capture.grab(), None)
      if not ok:
        if last is None and n > first:
          return
        raise DataError(f'{path}: ended after {n - 1} frames, before frame {last or first}')
      if bgr is not None:
        yield bgr
  finally:
    capture.release()


def to_rgb(bgr: np.ndarray) -> np.ndarray:
  """A BGR uint8 frame as float32 RGB in [0, 1]."""
  return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def frame_paths(folder: str | os.PathLike[str]) -> list[pathlib.Path]:
  """The image files of ``folder``, sorted by name."""
  paths = sorted(p for p in pathlib.Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS)
  if not paths:
    raise DataError(f'{folder}: no image files ({", ".join(IMAGE_EXTS)})')
  return paths


def read_frames(source: str, height: int, width: int, *, stride: int = 1,
                max_frames: int | None = None) -> Iterator[np.ndarray]:
  """float32 RGB [height, width, 3] in [0, 1] frames of an image folder or a video file:
  every ``stride``-th, at most ``max_frames``."""
  if os.path.isdir(source):
    rgb = (images.read_rgb(path) for path in frame_paths(source)[::stride])
  else:
    rgb = (to_rgb(bgr) for bgr in itertools.islice(bgr_frames(source), None, None, stride))
  yield from (images.resize(image, height, width)
              for image in itertools.islice(rgb, max_frames))
