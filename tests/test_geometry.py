"""Geometry: grid_sample vs torch (value and gradient), warps on a rendered plane scene,
forward splatting vs a brute-force reference, rotations, and check_grads on the warps."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from endofast3r_jax import geometry


# ------------------------------------------------------------------------------------ sampling

def _grid_with_edge_cases(rng, batch: int, h: int, w: int) -> np.ndarray:
  """Random grid in [-1.2, 1.2] with rows of exact pixel centres for both conventions."""
  grid = rng.uniform(-1.2, 1.2, (batch, h, w, 2)).astype(np.float32)
  grid[:, 0, :, 0] = np.linspace(-1, 1, w, dtype=np.float32)  # integers for align_corners=True
  grid[:, 0, :, 1] = 0.0
  grid[:, 1, :, :] = np.float32(-1.0)
  grid[:, 2, :, :] = np.float32(1.0)
  return grid


@pytest.mark.parametrize('align_corners', [True, False])
@pytest.mark.parametrize('padding_mode', ['zeros', 'border'])
def test_grid_sample_matches_torch_value_and_gradient(align_corners, padding_mode, rng):
  image = rng.random((2, 7, 9, 3), dtype=np.float32)
  grid = _grid_with_edge_cases(rng, 2, 5, 6)
  cotangent = rng.standard_normal((2, 5, 6, 3)).astype(np.float32)
  torch = pytest.importorskip('torch')
  image_t = torch.tensor(image.transpose(0, 3, 1, 2), requires_grad=True)
  grid_t = torch.tensor(grid, requires_grad=True)
  out_t = torch.nn.functional.grid_sample(image_t, grid_t, mode='bilinear',
                                          padding_mode=padding_mode, align_corners=align_corners)
  (out_t * torch.from_numpy(cotangent.transpose(0, 3, 1, 2))).sum().backward()

  def f(img, g):
    return geometry.grid_sample(img, g, align_corners, padding_mode)

  out, vjp = jax.vjp(f, jnp.asarray(image), jnp.asarray(grid))
  grad_image, grad_grid = vjp(jnp.asarray(cotangent))
  np.testing.assert_allclose(out, out_t.detach().numpy().transpose(0, 2, 3, 1), atol=1e-5)
  np.testing.assert_allclose(grad_image, image_t.grad.numpy().transpose(0, 2, 3, 1), atol=1e-5)
  np.testing.assert_allclose(grad_grid, grid_t.grad.numpy(), atol=1e-5)


def test_gradient_at_integer_coordinates_is_the_forward_difference():
  image = jnp.arange(5.0).reshape(1, 1, 5, 1) ** 2  # values 0, 1, 4, 9, 16 along x
  grad_x = jax.grad(lambda x: geometry.sample_pixels(image, x, jnp.zeros_like(x)).sum())(
      jnp.array([[[2.0]]]))
  assert float(grad_x[0, 0, 0]) == pytest.approx(9.0 - 4.0)


# ------------------------------------------------------------------------------------ cameras

def _intrinsics(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
  K = np.array([[0.82 * w, 0, 0.5 * w], [0, 1.02 * h, 0.5 * h], [0, 0, 1]], np.float32)
  return K, np.linalg.inv(K).astype(np.float32)


def _pose(rotvec, translation) -> np.ndarray:
  T = np.eye(4, dtype=np.float32)
  T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
  T[:3, 3] = translation
  return T


def test_backproject_then_project_with_identity_is_the_pixel_grid(rng):
  h, w = 6, 8
  K, K_inv = _intrinsics(h, w)
  depth = rng.uniform(1, 100, (2, h, w, 1)).astype(np.float32)
  points = geometry.backproject(depth, np.stack([K_inv] * 2))
  np.testing.assert_allclose(points[..., 2:], depth, rtol=1e-6)
  pixels = geometry.project(points, np.stack([K] * 2), np.stack([np.eye(4, dtype=np.float32)] * 2))
  np.testing.assert_allclose(pixels, np.broadcast_to(geometry.pixel_grid(h, w), pixels.shape),
                             atol=1e-4)


def test_identity_pose_and_zero_flow_give_the_identity_warp(rng):
  h, w = 16, 20
  K, K_inv = _intrinsics(h, w)
  image = rng.random((2, h, w, 3), dtype=np.float32)
  depth = rng.uniform(0.1, 150, (2, h, w, 1)).astype(np.float32)
  eye = np.stack([np.eye(4, dtype=np.float32)] * 2)
  warped = geometry.warp_by_depth(image, depth, np.stack([K] * 2), np.stack([K_inv] * 2), eye)
  np.testing.assert_allclose(warped, image, atol=1e-4)
  np.testing.assert_allclose(geometry.warp_by_flow(image, np.zeros((2, h, w, 2), np.float32)),
                             image, atol=1e-5)


def _texture(points: np.ndarray) -> np.ndarray:
  """A smooth RGB texture painted on the scene's surface (function of 3-D position)."""
  x, y, z = points[..., 0], points[..., 1], points[..., 2]
  channels = [0.5 + 0.2 * np.sin(0.9 * x + 0.5 * y + p) * np.cos(0.7 * y - 0.3 * z + 2 * p)
              for p in (0.0, 1.0, 2.0)]
  return np.stack(channels, axis=-1).astype(np.float32)


def _render_plane(K_inv, normal, offset, h, w, to_world=None):
  """Ray-cast the plane n·X = d: returns (depth [h, w], colour [h, w, 3])."""
  grid = np.asarray(geometry.pixel_grid(h, w), np.float64)
  rays = np.concatenate([grid, np.ones((h, w, 1))], -1) @ K_inv.T.astype(np.float64)
  depth = offset / (rays @ normal)
  points = rays * depth[..., None]
  world = points if to_world is None else to_world(points)
  return depth, _texture(world)


def test_warp_with_true_depth_and_pose_reproduces_the_target():
  h, w = 48, 64
  K, K_inv = _intrinsics(h, w)
  normal_t = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
  offset_t = 12.0
  T = _pose([0.02, -0.03, 0.01], [0.3, -0.2, 0.4]).astype(np.float64)  # target -> source camera
  R, t = T[:3, :3], T[:3, 3]
  depth_t, target = _render_plane(K_inv, normal_t, offset_t, h, w)
  normal_s = R @ normal_t
  offset_s = offset_t + normal_s @ t
  _, source = _render_plane(K_inv, normal_s, offset_s, h, w,
                            to_world=lambda p: (p - t) @ R)  # source camera -> target (world)
  batch = lambda a: np.asarray(a, np.float32)[None]
  warped = geometry.warp_by_depth(batch(source), batch(depth_t), batch(K), batch(K_inv), batch(T))
  pixels = np.asarray(geometry.project(geometry.backproject(batch(depth_t), batch(K_inv)),
                                       batch(K), batch(T)))[0]
  visible = ((pixels[..., 0] >= 0) & (pixels[..., 0] <= w - 1) & (pixels[..., 1] >= 0)
             & (pixels[..., 1] <= h - 1))
  assert visible.mean() > 0.7
  error = np.abs(np.asarray(warped)[0] - target)[visible]
  assert error.mean() < 2e-3 and error.max() < 2e-2
  unwarped = np.abs(source - target)[visible].mean()
  assert unwarped > 20 * error.mean()  # the motion is not negligible


def test_check_grads_on_the_warps(rng):
  h, w = 5, 6
  K, K_inv = _intrinsics(h, w)
  image = jnp.asarray(rng.random((1, h, w, 2), dtype=np.float32))
  depth = jnp.asarray(rng.uniform(5, 10, (1, h, w, 1)).astype(np.float32))
  T = jnp.asarray(_pose([0.01, 0.02, -0.01], [0.13, 0.07, 0.05])[None])
  warp = lambda img, d, pose: geometry.warp_by_depth(img, d, K[None], K_inv[None], pose,
                                                     padding_mode='zeros')
  check_grads(warp, (image, depth, T), order=1, modes=['rev'], eps=1e-3)
  flow = jnp.asarray(rng.uniform(-1.5, 1.5, (1, h, w, 2)).astype(np.float32)) + 0.37
  check_grads(geometry.warp_by_flow, (image, flow), order=1, modes=['rev'], eps=1e-3)


# ------------------------------------------------------------------------------------ splatting

def _splat_reference(flow: np.ndarray) -> np.ndarray:
  batch, h, w, _ = flow.shape
  counts = np.zeros((batch, h, w))
  for b in range(batch):
    for i in range(h):
      for j in range(w):
        y, x = i + flow[b, i, j, 0], j + flow[b, i, j, 1]
        for cy in (np.floor(y), np.floor(y) + 1):
          for cx in (np.floor(x), np.floor(x) + 1):
            if 0 <= cx <= w - 1 and 0 <= cy <= h - 1:
              counts[b, int(cy), int(cx)] += (1 - abs(x - cx)) * (1 - abs(y - cy))
  return counts[..., None]


def test_splat_count_matches_bruteforce_and_masks_disocclusions(rng):
  flow = rng.uniform(-2.5, 2.5, (2, 6, 7, 2)).astype(np.float32)
  np.testing.assert_allclose(geometry.splat_count(flow), _splat_reference(flow), atol=1e-5)
  shift = np.zeros((1, 6, 7, 2), np.float32)
  shift[..., 1] = 1.0  # every pixel lands one column to the right: column 0 receives nothing
  mask = np.asarray(geometry.occlusion_mask(shift))[0, ..., 0]
  assert not mask[:, 0].any() and mask[:, 1:].all()
  assert np.asarray(geometry.occlusion_mask(np.zeros_like(shift))).all()


# ------------------------------------------------------------------------------------ rotations

def test_rodrigues_pose_and_inverse(rng):
  rotvec = rng.uniform(-1, 1, (4, 3)).astype(np.float32)
  translation = rng.uniform(-1, 1, (4, 3)).astype(np.float32)
  np.testing.assert_allclose(geometry.rodrigues(rotvec), Rotation.from_rotvec(rotvec).as_matrix(),
                             atol=1e-6)
  T = geometry.pose_from_axis_angle(rotvec, translation)
  np.testing.assert_allclose(T[:, :3, 3], translation)
  np.testing.assert_allclose(T @ geometry.invert_pose(T), np.broadcast_to(np.eye(4), T.shape),
                             atol=1e-6)
  np.testing.assert_allclose(geometry.rodrigues(np.zeros((1, 3), np.float32)), np.eye(3)[None])


def test_rodrigues_gradient_at_zero_is_finite():
  grad = jax.grad(lambda v: geometry.pose_from_axis_angle(v, jnp.zeros(3)).sum())(jnp.zeros(3))
  assert np.isfinite(np.asarray(grad)).all()


def test_disp_to_depth_range():
  scaled, depth = geometry.disp_to_depth(jnp.array([0.0, 1.0]), 0.1, 150.0)
  np.testing.assert_allclose(depth, [150.0, 0.1], rtol=1e-6)
  np.testing.assert_allclose(scaled, 1.0 / np.asarray(depth), rtol=1e-6)
