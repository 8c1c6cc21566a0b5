"""Image and depth-map reading with checks that name the file, and the resize to network size.

Resize: the reference resizes with PIL LANCZOS (docs/data.md). Here ``cv2.INTER_AREA`` is
used when shrinking (box-filter antialiasing, the usual OpenCV stand-in for an antialiased
downscale; SCARED's 1280×1024 → 320×256 is an exact 4× box average) and ``cv2.INTER_CUBIC``
when enlarging. The two differ from LANCZOS by a few grey levels on sharp edges only.
"""

from __future__ import annotations

import os
from typing import Callable

import cv2
import numpy as np
from PIL import Image

from endofast3r_jax.data.errors import DataError

# The aspect ratio may differ from the target's by this much before a frame counts as the
# wrong size: a different aspect would silently change the intrinsics.
ASPECT_TOLERANCE = 0.02

Resize = Callable[[np.ndarray, int, int], np.ndarray]


def _context(where: str) -> str:
  return f' (split line {where})' if where else ''


def read_rgb(path: str | os.PathLike[str], where: str = '') -> np.ndarray:
  """An 8-bit image file as float32 RGB in [0, 1], [H, W, 3]."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise DataError(f'{path}: image file not found{_context(where)}')
  image = cv2.imread(path, cv2.IMREAD_COLOR)
  if image is None:
    raise DataError(f'{path}: cannot decode image (corrupt or not an image){_context(where)}')
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def check_aspect(image: np.ndarray, height: int, width: int, path: str, where: str = '') -> None:
  """Raises unless ``image`` has the aspect ratio of ``height × width`` (K is normalised by it)."""
  h, w = image.shape[:2]
  if abs((h / w) / (height / width) - 1.0) > ASPECT_TOLERANCE:
    raise DataError(f'{path}: image is {h}x{w} (HxW); expected the aspect of {height}x{width}'
                    f'{_context(where)}')


def resize(image: np.ndarray, height: int, width: int) -> np.ndarray:
  """Resizes [h, w, C] to [height, width, C]: INTER_AREA to shrink, INTER_CUBIC to enlarge."""
  h, w = image.shape[:2]
  if (h, w) == (height, width):
    return image
  interpolation = cv2.INTER_AREA if h >= height and w >= width else cv2.INTER_CUBIC
  out = cv2.resize(image, (width, height), interpolation=interpolation)
  if interpolation == cv2.INTER_CUBIC:
    out = np.clip(out, 0.0, 1.0)
  return out.reshape(height, width, *image.shape[2:])


def resize_lanczos(image: np.ndarray, height: int, width: int) -> np.ndarray:
  """The reference's resize: PIL LANCZOS of the 8-bit RGB [h, w, 3] image, aspect not kept."""
  pil = Image.fromarray(np.rint(image * 255.0).astype(np.uint8))
  return np.asarray(pil.resize((width, height), Image.LANCZOS), np.float32) / 255.0


def load_frame(path: str | os.PathLike[str], height: int, width: int, where: str = '',
               expected_size: tuple[int, int] | None = None
               ) -> tuple[np.ndarray, tuple[int, int]]:
  """Reads, checks and resizes one frame: (float32 [height, width, 3] in [0, 1], native (h, w)).

  ``expected_size`` (h, w), when given, is the exact size the file must have (e.g. the size of
  the other frames of the same sample); otherwise only the aspect ratio is checked.
  """
  path = os.fspath(path)
  image = read_rgb(path, where)
  size = image.shape[:2]
  if expected_size is not None and size != tuple(expected_size):
    raise DataError(f'{path}: image is {size[0]}x{size[1]} (HxW); expected '
                    f'{expected_size[0]}x{expected_size[1]} like the sample\'s first frame'
                    f'{_context(where)}')
  check_aspect(image, height, width, path, where)
  return resize(image, height, width), size


def read_uint16_depth(path: str | os.PathLike[str], scale: float, where: str = '') -> np.ndarray:
  """A 16-bit single-channel PNG as float32 depth = value / ``scale``, [H, W] (0 = invalid)."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise DataError(f'{path}: depth file not found{_context(where)}')
  depth = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if depth is None:
    raise DataError(f'{path}: cannot decode depth map{_context(where)}')
  if depth.ndim != 2 or depth.dtype != np.uint16:
    raise DataError(f'{path}: expected a single-channel uint16 depth PNG, got {depth.dtype} '
                    f'{depth.shape}{_context(where)}')
  return depth.astype(np.float32) / np.float32(scale)
