"""Losses vs independent implementations: torchmetrics MS-SSIM, and torch transcriptions of
Monodepth2's SSIM and AF-SfMLearner's smoothness terms (``layers.py``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import ndimage

from endofast3r_jax import losses


@pytest.fixture(scope='module')
def torch():
  return pytest.importorskip('torch')


@pytest.fixture(scope='module')
def torchmetrics_image():
  return pytest.importorskip('torchmetrics.image')


def _nchw(torch, x: np.ndarray):
  return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def _natural_pair(rng, batch: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
  """Smooth, textured 'tissue' images and a shifted, re-lit, noisy copy."""
  base = ndimage.gaussian_filter(rng.random((batch, h + 8, w + 8, 3)), sigma=(0, 4, 4, 0))
  base = (base - base.min()) / (base.max() - base.min())
  vessels = ndimage.gaussian_filter((rng.random((batch, h + 8, w + 8, 1)) > 0.995) * 1.0,
                                    sigma=(0, 2, 2, 0))
  scene = np.clip(0.8 * base + 3 * vessels, 0, 1)
  x = scene[:, 4:4 + h, 4:4 + w]
  y = np.clip(1.1 * scene[:, 6:6 + h, 3:3 + w] + 0.02 * rng.standard_normal((batch, h, w, 3)),
              0, 1)
  return x.astype(np.float32), y.astype(np.float32)


def _torchmetrics_ms_ssim(torch, torchmetrics_image, x: np.ndarray, y: np.ndarray) -> float:
  metric = torchmetrics_image.MultiScaleStructuralSimilarityIndexMeasure(data_range=1.0)
  return float(metric(_nchw(torch, x).double(), _nchw(torch, y).double()))


@pytest.mark.parametrize('kind', ['random', 'natural'])
def test_ms_ssim_matches_torchmetrics_at_256x320(kind, rng, torch, torchmetrics_image):
  if kind == 'random':
    x = rng.random((2, 256, 320, 3), dtype=np.float32)
    y = np.clip(x + 0.15 * rng.standard_normal(x.shape), 0, 1).astype(np.float32)
  else:
    x, y = _natural_pair(rng, 2, 256, 320)
  ours = float(jax.jit(losses.ms_ssim)(x, y))
  assert ours == pytest.approx(_torchmetrics_ms_ssim(torch, torchmetrics_image, x, y), abs=1e-5)


def test_ms_ssim_gradient_matches_torchmetrics(rng, torch, torchmetrics_image):
  x, y = _natural_pair(rng, 1, 176, 176)
  x_t = _nchw(torch, x).double().requires_grad_(True)
  metric = torchmetrics_image.MultiScaleStructuralSimilarityIndexMeasure(data_range=1.0)
  metric(x_t, _nchw(torch, y).double()).backward()
  grad = jax.jit(jax.grad(losses.ms_ssim))(x, y)
  expected = x_t.grad.numpy().transpose(0, 2, 3, 1)
  np.testing.assert_allclose(grad, expected, atol=1e-6 + 1e-3 * np.abs(expected).max())


def test_ms_ssim_identical_images_and_size_check(rng):
  x = rng.random((1, 96, 112, 1), dtype=np.float32)
  assert float(losses.ms_ssim(x, x)) == pytest.approx(1.0, abs=1e-5)
  with pytest.raises(ValueError, match='too small'):
    losses.ms_ssim(x[:, :80], x[:, :80])


def test_reflect_filter_matrix_is_reflect_pad_then_valid_filter(rng):
  kernel = losses.gaussian_kernel(1.5)
  for size in (6, 11, 40):
    signal = rng.standard_normal(size).astype(np.float32)
    padded = np.pad(signal.astype(np.float64), 5, mode='reflect')
    expected = np.correlate(padded, kernel.astype(np.float64), mode='valid')
    matrix = losses.reflect_filter_matrix(size, tuple(float(w) for w in kernel))
    np.testing.assert_allclose(matrix @ signal, expected, atol=1e-6)
  with pytest.raises(ValueError, match='more than 5 samples'):
    losses.reflect_filter_matrix(5, tuple(float(w) for w in kernel))


def test_check_grads_on_ms_ssim(rng):
  x, y = _natural_pair(rng, 1, 96, 96)
  f = jax.jit(lambda a: losses.ms_ssim(a, jnp.asarray(y[..., :1])))
  check_grads(f, (jnp.asarray(x[..., :1]),), order=1, modes=['rev'], eps=1e-3)


def _torch_ssim(torch, x, y):
  """Monodepth2's ``layers.SSIM`` (transcribed): ReflectionPad(1) + AvgPool2d(3, 1)."""
  F = torch.nn.functional
  x, y = F.pad(x, (1, 1, 1, 1), mode='reflect'), F.pad(y, (1, 1, 1, 1), mode='reflect')
  pool = lambda t: F.avg_pool2d(t, 3, 1)
  mu_x, mu_y = pool(x), pool(y)
  sigma_x = pool(x**2) - mu_x**2
  sigma_y = pool(y**2) - mu_y**2
  sigma_xy = pool(x * y) - mu_x * mu_y
  c1, c2 = 0.01**2, 0.03**2
  n = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
  d = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
  return torch.clamp((1 - n / d) / 2, 0, 1)


def test_ssim_matches_monodepth2(rng, torch):
  x = rng.random((2, 32, 40, 3), dtype=np.float32)
  y = np.clip(x + 0.2 * rng.standard_normal(x.shape), 0, 1).astype(np.float32)
  expected = _torch_ssim(torch, _nchw(torch, x), _nchw(torch, y)).numpy().transpose(0, 2, 3, 1)
  np.testing.assert_allclose(losses.ssim_loss(x, y), expected, atol=1e-5)


def test_ssim_on_smooth_images_matches_the_float64_formula(rng, torch):
  """On smooth images E[x²] − E[x]² cancels badly in float32: torch's own float32 SSIM is off
  from the float64 value by up to 7e-5 here; the shifted (co)variances stay within 3e-5."""
  x, y = _natural_pair(rng, 2, 32, 40)
  expected = _torch_ssim(torch, _nchw(torch, x).double(),
                         _nchw(torch, y).double()).numpy().transpose(0, 2, 3, 1)
  np.testing.assert_allclose(losses.ssim_loss(x, y), expected, atol=3e-5)


def _torch_smooth(torch, disp, img):
  gx = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])
  gy = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])
  ix = torch.mean(torch.abs(img[:, :, :, :-1] - img[:, :, :, 1:]), 1, keepdim=True)
  iy = torch.mean(torch.abs(img[:, :, :-1, :] - img[:, :, 1:, :]), 1, keepdim=True)
  return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def _torch_smooth_bright(torch, transform, target, pred, mask):
  tx = torch.mean(torch.abs(transform[:, :, :, :-1] - transform[:, :, :, 1:]), 1, keepdim=True)
  ty = torch.mean(torch.abs(transform[:, :, :-1, :] - transform[:, :, 1:, :]), 1, keepdim=True)
  r = target - pred
  rx = torch.mean(torch.abs(r[:, :, :, :-1] - r[:, :, :, 1:]), 1, keepdim=True)
  ry = torch.mean(torch.abs(r[:, :, :-1, :] - r[:, :, 1:, :]), 1, keepdim=True)
  mx, my = mask[:, :, :, :-1], mask[:, :, :-1, :]
  return ((tx * torch.exp(-rx) * mx).sum() / mx.sum() + (ty * torch.exp(-ry) * my).sum() / my.sum())


def test_smoothness_terms_match_the_reference(rng, torch):
  b, h, w = 2, 24, 30
  img, reg = _natural_pair(rng, b, h, w)
  disp = rng.random((b, h, w, 1), dtype=np.float32)
  flow = rng.standard_normal((b, h, w, 2)).astype(np.float32)
  transform = np.tanh(rng.standard_normal((b, h, w, 3))).astype(np.float32)
  mask = (rng.random((b, h, w, 1)) > 0.3).astype(np.float32)
  np.testing.assert_allclose(losses.edge_aware_smoothness(flow, img),
                             float(_torch_smooth(torch, _nchw(torch, flow), _nchw(torch, img))),
                             rtol=1e-5)
  norm = disp / (disp.mean(axis=(1, 2), keepdims=True) + 1e-7)
  np.testing.assert_allclose(losses.disparity_smoothness(disp, img),
                             float(_torch_smooth(torch, _nchw(torch, norm), _nchw(torch, img))),
                             rtol=1e-5)
  expected = _torch_smooth_bright(torch, *(_nchw(torch, a) for a in (transform, img, reg, mask)))
  np.testing.assert_allclose(losses.transform_smoothness(transform, img, reg, mask),
                             float(expected), rtol=1e-5)
  l1 = np.abs(transform - reg).mean(-1, keepdims=True)
  np.testing.assert_allclose(losses.transform_constraint(transform, reg, mask),
                             (l1 * mask).sum() / mask.sum(), rtol=1e-5)


def test_reprojection_loss_is_the_reference_composition(rng, torch, torchmetrics_image):
  x, y = _natural_pair(rng, 2, 192, 192)
  mask = (rng.random((2, 192, 192, 1)) > 0.2).astype(np.float32)
  ms = _torchmetrics_ms_ssim(torch, torchmetrics_image, x, y)
  l1 = np.abs(y - x).mean(-1, keepdims=True)
  expected = ((0.9 * (1 - ms) + 0.1 * l1) * mask).sum() / mask.sum()
  ours = jax.jit(losses.reprojection_loss)(x, y, mask)
  assert float(ours) == pytest.approx(expected, abs=1e-5)
  assert float(losses.masked_mean(jnp.ones((1, 4, 4, 1)), jnp.zeros((1, 4, 4, 1)))) == 0.0


def test_reprojection_losses_of_several_groups_are_each_groups_own(rng, torch,
                                                                   torchmetrics_image):
  """Three groups of 2 images, each with its own noise level and mask: each value is that
  group's torchmetrics MS-SSIM and masked L1, not a mean over the merged batch."""
  groups = []
  for noise in (0.0, 0.05, 0.2):
    x, y = _natural_pair(rng, 2, 176, 176)
    y = np.clip(y + noise * rng.standard_normal(y.shape), 0, 1).astype(np.float32)
    groups.append((x, y, (rng.random((2, 176, 176, 1)) > noise).astype(np.float32)))
  preds, targets, masks = (np.stack(a) for a in zip(*groups))
  ours = np.asarray(jax.jit(losses.reprojection_losses)(preds, targets, masks, 0.8))
  expected = []
  for x, y, mask in groups:
    ms = _torchmetrics_ms_ssim(torch, torchmetrics_image, x, y)
    l1 = np.abs(y - x).mean(-1, keepdims=True)
    expected.append(((0.8 * (1 - ms) + 0.2 * l1) * mask).sum() / mask.sum())
  assert len(set(np.round(expected, 3))) == 3
  np.testing.assert_allclose(ours, expected, rtol=1e-5)
  single = [float(losses.reprojection_loss(x, y, m, 0.8)) for x, y, m in groups]
  np.testing.assert_allclose(ours, single, rtol=1e-6)
