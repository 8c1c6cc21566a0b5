"""The ViTs' exact GELU against torch's nn.GELU(): values, gradients and dtype."""

import jax
import jax.numpy as jnp
import numpy as np
import torch

from endofast3r_jax.models.activations import exact_gelu


def _inputs(rng) -> np.ndarray:
  tails = np.array([-12, -8, -5, -3, -1e-3, 0, 1e-3, 3, 5, 8, 12], np.float32)
  return np.concatenate([rng.standard_normal(20000).astype(np.float32) * 4, tails])


def test_exact_gelu_matches_torch_values_and_gradients(rng):
  x = _inputs(rng)
  x64 = torch.from_numpy(x.astype(np.float64)).requires_grad_()
  ref = torch.nn.functional.gelu(x64)
  ref.sum().backward()
  ours = np.asarray(exact_gelu(jnp.asarray(x)))
  torch32 = torch.nn.functional.gelu(torch.from_numpy(x)).numpy()
  # As close to the float64 GELU as torch's own float32 result is.
  assert np.max(np.abs(ours - ref.detach().numpy())) <= 2e-6
  assert np.max(np.abs(ours - torch32)) <= 2e-6
  np.testing.assert_allclose(ours, np.asarray(jax.nn.gelu(x, approximate=False)), atol=2e-6,
                             rtol=0)
  grad = np.asarray(jax.grad(lambda v: jnp.sum(exact_gelu(v)))(jnp.asarray(x)))
  np.testing.assert_allclose(grad, x64.grad.numpy(), atol=2e-6, rtol=1e-5)


def test_exact_gelu_keeps_bfloat16():
  x = jnp.linspace(-4, 4, 64, dtype=jnp.bfloat16)
  out = exact_gelu(x)
  assert out.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(out, np.float32),
                             np.asarray(exact_gelu(x.astype(jnp.float32))), atol=3e-2)
