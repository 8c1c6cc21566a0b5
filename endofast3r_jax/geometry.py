"""Camera geometry: pure, jit-able, differentiable functions (rotations, poses, warping)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

RODRIGUES_EPS = 1e-7  # Monodepth2's rot_from_axisangle: a = v / (theta + 1e-7)


def _skew(a: jnp.ndarray) -> jnp.ndarray:
  x, y, z = a[..., 0], a[..., 1], a[..., 2]
  zero = jnp.zeros_like(x)
  return jnp.stack([
      jnp.stack([zero, -z, y], -1),
      jnp.stack([z, zero, -x], -1),
      jnp.stack([-y, x, zero], -1),
  ], -2)


def rodrigues(axis_angle: jnp.ndarray) -> jnp.ndarray:
  """[..., 3] axis-angle -> [..., 3, 3] rotation: R = cos θ I + (1 - cos θ) a aᵀ + sin θ [a]×."""
  squared = jnp.sum(axis_angle * axis_angle, axis=-1, keepdims=True)
  # ‖v‖ with torch.norm's zero gradient at v = 0 (jnp.linalg.norm's is NaN there).
  theta = jnp.where(squared > 0, jnp.sqrt(jnp.where(squared > 0, squared, 1.0)), 0.0)
  axis = axis_angle / (theta + RODRIGUES_EPS)
  cos = jnp.cos(theta)[..., None]
  sin = jnp.sin(theta)[..., None]
  outer = axis[..., :, None] * axis[..., None, :]
  eye = jnp.eye(3, dtype=axis_angle.dtype)
  return cos * eye + (1.0 - cos) * outer + sin * _skew(axis)


def pose_from_axis_angle(axis_angle: jnp.ndarray, translation: jnp.ndarray) -> jnp.ndarray:
  """[..., 3] rotation and [..., 3] translation -> [..., 4, 4] T = [R | t] (Trans(t)·R)."""
  rotation = rodrigues(axis_angle)
  top = jnp.concatenate([rotation, translation[..., :, None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype),
                            top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def invert_pose(pose: jnp.ndarray) -> jnp.ndarray:
  """Inverse of a rigid [..., 4, 4] transform: [Rᵀ | -Rᵀ t]."""
  rotation_t = jnp.swapaxes(pose[..., :3, :3], -1, -2)
  translation = -(rotation_t @ pose[..., :3, 3:4])
  top = jnp.concatenate([rotation_t, translation], axis=-1)
  return jnp.concatenate([top, pose[..., 3:4, :]], axis=-2)


# ------------------------------------------------------------------------------------ depth

def disp_to_depth(disp: jnp.ndarray, min_depth: float = 0.1,
                  max_depth: float = 150.0) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Sigmoid disparity -> (scaled disparity, depth in [min, max]), Monodepth2's
  ``layers.disp_to_depth``. Works on numpy and jax arrays alike."""
  min_disp = 1.0 / max_depth
  max_disp = 1.0 / min_depth
  scaled_disp = min_disp + (max_disp - min_disp) * disp
  return scaled_disp, 1.0 / scaled_disp


# ------------------------------------------------------------------------------------ cameras

PROJECTION_EPS = 1e-7  # Monodepth2's Project3D: xy / (z + 1e-7)
_HI = jax.lax.Precision.HIGHEST  # TF32 matmuls would move pixels by ~0.1 px at depth 150


def pixel_grid(height: int, width: int, dtype=jnp.float32) -> jnp.ndarray:
  """[H, W, 2] pixel coordinates (x, y) of the pixel centres: x = column, y = row."""
  ys, xs = jnp.meshgrid(jnp.arange(height, dtype=dtype), jnp.arange(width, dtype=dtype),
                        indexing='ij')
  return jnp.stack([xs, ys], axis=-1)


def backproject(depth: jnp.ndarray, K_inv: jnp.ndarray) -> jnp.ndarray:
  """Depth [B, H, W] or [B, H, W, 1] and K⁻¹ [B, 3, 3] -> camera points [B, H, W, 3].

  X = D(u, v) · K⁻¹ [u, v, 1]ᵀ (Monodepth2's ``BackprojectDepth``).
  """
  if depth.ndim == 4:
    chex.assert_axis_dimension(depth, 3, 1)
    depth = depth[..., 0]
  chex.assert_rank(depth, 3)
  chex.assert_shape(K_inv, (depth.shape[0], 3, 3))
  height, width = depth.shape[1:]
  grid = pixel_grid(height, width, depth.dtype)
  homogeneous = jnp.concatenate([grid, jnp.ones((height, width, 1), depth.dtype)], axis=-1)
  rays = jnp.einsum('bij,hwj->bhwi', K_inv[:, :3, :3], homogeneous, precision=_HI)
  return depth[..., None] * rays


def project(points: jnp.ndarray, K: jnp.ndarray, T: jnp.ndarray,
            eps: float = PROJECTION_EPS) -> jnp.ndarray:
  """Camera points [B, H, W, 3] -> pixel coordinates (x, y) [B, H, W, 2] in the camera K·T.

  P = (K T)[:3], [x, y] = (P X)[:2] / ((P X)[2] + eps) (Monodepth2's ``Project3D`` before
  its normalisation to [-1, 1]; see ``pixels_to_grid``).
  """
  chex.assert_rank(points, 4)
  chex.assert_axis_dimension(points, 3, 3)
  batch = points.shape[0]
  chex.assert_shape(K, (batch, 3, 3))
  chex.assert_shape(T, (batch, 4, 4))
  P = jnp.einsum('bij,bjk->bik', K, T[:, :3, :], precision=_HI)
  cam = jnp.einsum('bij,bhwj->bhwi', P[:, :, :3], points, precision=_HI) + P[:, None, None, :, 3]
  return cam[..., :2] / (cam[..., 2:3] + eps)


def pixels_to_grid(pixels: jnp.ndarray) -> jnp.ndarray:
  """Pixel coordinates (x, y) [..., H, W, 2] -> grid_sample coordinates in [-1, 1].

  Normalised by (W - 1, H - 1), as the reference does; pair it with align_corners=True.
  """
  height, width = pixels.shape[-3], pixels.shape[-2]
  scale = jnp.array([width - 1, height - 1], dtype=pixels.dtype)
  return (pixels / scale - 0.5) * 2.0


# ------------------------------------------------------------------------------------ sampling

def _unnormalize(coord: jnp.ndarray, size: int, align_corners: bool) -> jnp.ndarray:
  if align_corners:
    return (coord + 1.0) / 2.0 * (size - 1)
  return ((coord + 1.0) * size - 1.0) / 2.0


def _clip_border(coord: jnp.ndarray, size: int) -> jnp.ndarray:
  # torch's clip_coordinates_set_grad: value and gradient 0 at or beyond either edge (a
  # jnp.clip would hand half the gradient through at exactly 0 and size - 1).
  limit = jnp.asarray(size - 1, coord.dtype)
  return jnp.where(coord <= 0, jnp.zeros_like(coord), jnp.where(coord >= limit, limit, coord))


def sample_pixels(image: jnp.ndarray, x: jnp.ndarray, y: jnp.ndarray,
                  padding_mode: str = 'zeros') -> jnp.ndarray:
  """Bilinear sampling of image [B, H, W, C] at pixel coordinates x, y [B, h, w].

  Corners are floor(x) and floor(x) + 1, so at integer coordinates the gradient is the forward
  difference, as in torch's grid sampler. Out-of-image corners contribute zero; with
  ``padding_mode='border'`` the coordinates are first clipped to the image.
  """
  chex.assert_rank(image, 4)
  chex.assert_equal_shape([x, y])
  batch, height, width, channels = image.shape
  if padding_mode == 'border':
    x, y = _clip_border(x, width), _clip_border(y, height)
  elif padding_mode != 'zeros':
    raise ValueError(f"padding_mode must be 'zeros' or 'border', got {padding_mode!r}")
  x0 = jnp.floor(x)
  y0 = jnp.floor(y)
  x1 = x0 + 1.0
  y1 = y0 + 1.0
  flat = image.reshape(batch, height * width, channels)
  out_shape = x.shape + (channels,)

  def corner(cx, cy, weight):
    valid = (cx >= 0) & (cx <= width - 1) & (cy >= 0) & (cy <= height - 1)
    ix = jnp.clip(cx, 0, width - 1).astype(jnp.int32)
    iy = jnp.clip(cy, 0, height - 1).astype(jnp.int32)
    index = (iy * width + ix).reshape(batch, -1)
    values = jnp.take_along_axis(flat, index[..., None], axis=1).reshape(out_shape)
    return values * jnp.where(valid, weight, 0.0)[..., None]

  return (corner(x0, y0, (x1 - x) * (y1 - y)) + corner(x1, y0, (x - x0) * (y1 - y))
          + corner(x0, y1, (x1 - x) * (y - y0)) + corner(x1, y1, (x - x0) * (y - y0)))


def grid_sample(image: jnp.ndarray, grid: jnp.ndarray, align_corners: bool,
                padding_mode: str = 'zeros') -> jnp.ndarray:
  """``F.grid_sample(mode='bilinear')`` for NHWC: image [B, H, W, C], grid [B, h, w, 2] (x, y)."""
  chex.assert_rank(grid, 4)
  chex.assert_axis_dimension(grid, 3, 2)
  chex.assert_axis_dimension(grid, 0, image.shape[0])
  height, width = image.shape[1:3]
  x = _unnormalize(grid[..., 0], width, align_corners)
  y = _unnormalize(grid[..., 1], height, align_corners)
  return sample_pixels(image, x, y, padding_mode)


def warp_by_depth(image: jnp.ndarray, depth: jnp.ndarray, K: jnp.ndarray, K_inv: jnp.ndarray,
                  T: jnp.ndarray, padding_mode: str = 'border',
                  align_corners: bool = True) -> jnp.ndarray:
  """Resample the source image [B, H, W, C] into the target view.

  ``depth`` [B, H, W(, 1)] is the target depth, ``T`` [B, 4, 4] maps target-camera points into
  the source camera (``cam_T_cam``). The reference samples with border padding and
  align_corners=True (``trainer_end_to_end.generate_images_pred``).
  """
  grid = pixels_to_grid(project(backproject(depth, K_inv), K, T))
  return grid_sample(image, grid, align_corners, padding_mode)


def flow_to_pixels(flow: jnp.ndarray) -> jnp.ndarray:
  """Flow [B, H, W, 2] in (dy, dx) order -> sampling positions (x, y) = (j + dx, i + dy)."""
  chex.assert_rank(flow, 4)
  chex.assert_axis_dimension(flow, 3, 2)
  grid = pixel_grid(flow.shape[1], flow.shape[2], flow.dtype)
  return grid + flow[..., ::-1]


def warp_by_flow(image: jnp.ndarray, flow: jnp.ndarray, padding_mode: str = 'border',
                 align_corners: bool = True) -> jnp.ndarray:
  """AF-SfMLearner's ``SpatialTransformer``: sample image [B, H, W, C] at grid + flow.

  ``flow`` [B, H, W, 2] holds (dy, dx) in pixels (the reference's 'ij' meshgrid order). The
  reference normalises by (size - 1), i.e. align_corners=True semantics; its released code calls
  grid_sample without the flag, which means align_corners=False in PyTorch >= 1.3 (docs/objective.md).
  """
  chex.assert_equal_shape_prefix([image, flow], 3)
  return grid_sample(image, pixels_to_grid(flow_to_pixels(flow)), align_corners, padding_mode)


def splat_count(flow: jnp.ndarray) -> jnp.ndarray:
  """Forward bilinear splatting of ones along flow [B, H, W, 2] (dy, dx) -> counts [B, H, W, 1].

  Every pixel deposits bilinear weights on the 4 pixels around grid + flow; corners outside the
  image are dropped (AF-SfMLearner's ``get_corresponding_map``). Piecewise constant in the flow,
  so it carries no gradient.
  """
  flow = jax.lax.stop_gradient(flow)
  batch, height, width, _ = flow.shape
  pixels = flow_to_pixels(flow).reshape(batch, -1, 2)
  x, y = pixels[..., 0], pixels[..., 1]
  x0, y0 = jnp.floor(x), jnp.floor(y)
  counts = jnp.zeros((batch, height * width), flow.dtype)
  rows = jnp.arange(batch)[:, None]
  for cx, wx in ((x0, x0 + 1.0 - x), (x0 + 1.0, x - x0)):
    for cy, wy in ((y0, y0 + 1.0 - y), (y0 + 1.0, y - y0)):
      valid = (cx >= 0) & (cx <= width - 1) & (cy >= 0) & (cy <= height - 1)
      index = (jnp.clip(cy, 0, height - 1) * width + jnp.clip(cx, 0, width - 1)).astype(jnp.int32)
      counts = counts.at[rows, index].add(jnp.where(valid, wx * wy, 0.0))
  return counts.reshape(batch, height, width, 1)


def occlusion_mask(reverse_flow: jnp.ndarray, threshold: float = 0.95) -> jnp.ndarray:
  """AF-SfMLearner's ``get_occu_mask_backward``: 1 where the splat count of the reverse flow
  (target -> source) exceeds ``threshold``, else 0; [B, H, W, 1], no gradient."""
  return (splat_count(reverse_flow) > threshold).astype(reverse_flow.dtype)
