"""Image resizing with the exact semantics of ``torch.nn.functional.interpolate`` (no antialias).

``jax.image.resize`` follows a different coordinate rule and kernel, so the ports here build,
per axis, a static (out, in) interpolation matrix in numpy and apply its few nonzeros per row as
gathers. That is exact, jit-able (shapes are static) and differentiable.
All functions take NHWC arrays.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

CUBIC_A = -0.75  # PyTorch's (and OpenCV's) bicubic convolution coefficient.


def _source_coords(out_size: int, in_size: int, align_corners: bool,
                   scale_factor: float | None) -> np.ndarray:
  # torch computes the scale and the source coordinates in float32 for float32 inputs;
  # doing the same keeps the sampling positions (and so the results) bit-compatible.
  f32 = np.float32
  dst = np.arange(out_size, dtype=f32)
  if align_corners:
    if out_size <= 1:
      return np.zeros(out_size, dtype=f32)
    return f32(f32(in_size - 1) / f32(out_size - 1)) * dst
  scale = f32(1.0 / scale_factor) if scale_factor is not None else f32(f32(in_size) / f32(out_size))
  return scale * (dst + f32(0.5)) - f32(0.5)


def _cubic_weights(t: np.ndarray) -> np.ndarray:
  a = CUBIC_A

  def near(x):  # |x| <= 1
    return ((a + 2) * x - (a + 3)) * x * x + 1

  def far(x):  # 1 < |x| < 2
    return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

  return np.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)


def interpolation_matrix(in_size: int, out_size: int, mode: str, align_corners: bool = False,
                         scale_factor: float | None = None) -> np.ndarray:
  """The (out, in) matrix M with ``y = M @ x`` along one axis, as torch interpolates it."""
  matrix = np.zeros((out_size, in_size), dtype=np.float64)
  rows = np.arange(out_size)
  if mode == 'nearest':
    scale = np.float32(1.0 / scale_factor if scale_factor is not None else in_size / out_size)
    src = np.minimum(np.floor(rows.astype(np.float32) * scale).astype(np.int64), in_size - 1)
    matrix[rows, src] = 1.0
    return matrix
  src = _source_coords(out_size, in_size, align_corners, scale_factor)
  if mode == 'bilinear':
    src = np.maximum(src, np.float32(0.0))
    lo = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    hi = np.minimum(lo + 1, in_size - 1)
    frac = (src - lo.astype(np.float32)).astype(np.float64)
    np.add.at(matrix, (rows, lo), 1.0 - frac)
    np.add.at(matrix, (rows, hi), frac)
    return matrix
  if mode == 'bicubic':
    base = np.floor(src).astype(np.int64)
    weights = _cubic_weights((src - base.astype(np.float32)).astype(np.float64))
    for tap in range(4):
      np.add.at(matrix, (rows, np.clip(base - 1 + tap, 0, in_size - 1)), weights[:, tap])
    return matrix
  raise ValueError(f'unknown interpolation mode {mode!r}')


def _taps(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The nonzeros of each row of an (out, in) matrix: source indices and weights [out, k],
  padded with weight 0 to the longest row (2 taps for bilinear, 4 for bicubic, 1 nearest)."""
  rows = [np.flatnonzero(row) for row in matrix]
  k = max(1, max(len(r) for r in rows))
  indices = np.zeros((len(rows), k), np.int32)
  weights = np.zeros((len(rows), k), np.float32)
  for o, cols in enumerate(rows):
    indices[o, :len(cols)] = cols
    weights[o, :len(cols)] = matrix[o, cols]
  return indices, weights


def _gather_taps(x: jnp.ndarray, indices: np.ndarray, weights: np.ndarray,
                 axis: int) -> jnp.ndarray:
  shape = [1] * x.ndim
  shape[axis] = len(indices)
  out = None
  for t in range(indices.shape[1]):
    weight = jnp.asarray(weights[:, t], x.dtype).reshape(shape)
    term = jnp.take(x, indices[:, t], axis=axis) * weight
    out = term if out is None else out + term
  return out


def _along_axis(x: jnp.ndarray, matrix: np.ndarray, axis: int) -> jnp.ndarray:
  """``matrix`` applied along ``axis`` as a few gathers, not a dense product (docs/training.md,
  "CPU kernel libraries"); the gradient gathers with the transposed matrix's taps, because the
  scatter that autodiff would make of a gather is slow on CPU."""
  forward, backward = _taps(matrix), _taps(matrix.T)

  @jax.custom_vjp
  def apply(v):
    return _gather_taps(v, *forward, axis)

  apply.defvjp(lambda v: (apply(v), None),
               lambda _, g: (_gather_taps(g, *backward, axis),))
  return apply(x)


def _apply(x: jnp.ndarray, mh: np.ndarray, mw: np.ndarray) -> jnp.ndarray:
  if x.ndim != 4:
    raise ValueError(f'expected an NHWC array, got shape {x.shape}')
  return _along_axis(_along_axis(x, mh, 1), mw, 2)


def _output_size(in_hw: Sequence[int], size: Sequence[int] | None,
                 scale_factor: float | Sequence[float] | None) -> tuple[tuple[int, int],
                                                                       tuple[float, float] | None]:
  if (size is None) == (scale_factor is None):
    raise ValueError('give exactly one of size and scale_factor')
  if size is not None:
    return (int(size[0]), int(size[1])), None
  factors = ((scale_factor, scale_factor) if np.isscalar(scale_factor) else tuple(scale_factor))
  out = tuple(int(np.floor(n * f)) for n, f in zip(in_hw, factors))
  return out, factors


def resize(x: jnp.ndarray, size: Sequence[int] | None = None, *, mode: str,
           scale_factor: float | Sequence[float] | None = None,
           align_corners: bool = False) -> jnp.ndarray:
  """``F.interpolate(x, size | scale_factor, mode, align_corners)`` for an NHWC array."""
  (out_h, out_w), factors = _output_size(x.shape[1:3], size, scale_factor)
  fh, fw = factors if factors is not None else (None, None)
  mh = interpolation_matrix(x.shape[1], out_h, mode, align_corners, fh)
  mw = interpolation_matrix(x.shape[2], out_w, mode, align_corners, fw)
  return _apply(x, mh, mw)


def resize_bilinear(x: jnp.ndarray, size: Sequence[int], align_corners: bool) -> jnp.ndarray:
  return resize(x, size, mode='bilinear', align_corners=align_corners)


def resize_bicubic(x: jnp.ndarray, size: Sequence[int] | None = None,
                   scale_factor: float | Sequence[float] | None = None,
                   align_corners: bool = False) -> jnp.ndarray:
  return resize(x, size, mode='bicubic', scale_factor=scale_factor, align_corners=align_corners)


def resize_nearest(x: jnp.ndarray, size: Sequence[int]) -> jnp.ndarray:
  return resize(x, size, mode='nearest')
