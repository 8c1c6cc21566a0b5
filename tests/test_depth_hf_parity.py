"""Parity of the Flax Depth Anything V2 with HF transformers' DepthAnythingForDepthEstimation.

The HF model is built at the real Depth-Anything-V2-Small-hf config with seeded random weights,
written with ``save_pretrained`` (the hub's safetensors naming) and loaded by our importer.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip('torch')
transformers = pytest.importorskip('transformers')

from endofast3r_jax.pretrained import depth_anything_v2  # noqa: E402

TOL = 1e-4  # max |delta| <= TOL * max |reference|


def _small_config() -> 'transformers.DepthAnythingConfig':
  backbone = transformers.Dinov2Config(
      hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4, patch_size=14,
      image_size=518, layerscale_value=1.0, out_indices=[3, 6, 9, 12], apply_layernorm=True,
      reshape_hidden_states=False)
  return transformers.DepthAnythingConfig(
      backbone_config=backbone, neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
      head_hidden_size=32, reassemble_factors=[4, 2, 1, 0.5], depth_estimation_type='relative',
      max_depth=1)


@pytest.fixture(scope='module')
def hf_model(tmp_path_factory):
  torch.manual_seed(0)
  model = transformers.DepthAnythingForDepthEstimation(_small_config()).eval()
  with torch.no_grad():
    # Perturb every tensor (biases, norms, LayerScale, pos-embed included) so that a wrong
    # mapping of any of them shows, and widen conv3 so the disparity varies over the image.
    for p in model.parameters():
      p.add_(0.02 * torch.randn_like(p))
    model.head.conv3.weight.mul_(300.0)
    model.head.conv3.bias.fill_(0.3)
  path = tmp_path_factory.mktemp('hf_small')
  model.save_pretrained(path)
  net, variables = depth_anything_v2(path / 'model.safetensors', head='relative')
  return model, net, variables


def _reference(model, x: np.ndarray) -> np.ndarray:
  with torch.no_grad():
    return model(pixel_values=torch.from_numpy(x).permute(0, 3, 1, 2)).predicted_depth.numpy()


@pytest.mark.parametrize('hw', [(256, 320), (518, 518)])
def test_relative_head_matches_hf(hf_model, hw, rng):
  model, net, variables = hf_model
  x = rng.standard_normal((1, *hw, 3)).astype(np.float32)
  ref = _reference(model, x)
  assert net.pos_embed_interpolation == 'hf'
  out = np.asarray(jax.jit(net.apply)(variables, jnp.asarray(x)))
  assert out.shape == ref.shape == (1, hw[0] // 14 * 14, hw[1] // 14 * 14)
  assert ref.std() > 0.05 * np.abs(ref).max()  # a non-trivial map
  np.testing.assert_array_less(np.abs(out - ref).max(), TOL * np.abs(ref).max())


def _endofast3r_reference(model, x: np.ndarray) -> list[np.ndarray]:
  """Endo-FASt3r's depth forward (networks/endo_fast3r_depth.py) run on HF's modules."""
  f = torch.nn.functional
  pixels = torch.from_numpy(x).permute(0, 3, 1, 2)
  height, width = pixels.shape[2:]
  with torch.no_grad():
    maps = model.backbone.forward_with_filtered_kwargs(pixels).feature_maps
    fused = model.neck(maps, height // 14, width // 14)
    disps = []
    for s in range(4):
      y = model.head.conv1(fused[3 - s])
      y = f.interpolate(y, (height // 2 ** s, width // 2 ** s), mode='bilinear',
                        align_corners=True)
      y = torch.sigmoid(model.head.conv3(torch.relu(model.head.conv2(y))))
      disps.append(y.permute(0, 2, 3, 1).numpy())
  return disps


def test_endofast3r_head_matches_reference(hf_model, rng):
  model, net, variables = hf_model
  x = rng.uniform(0, 1, (1, 256, 320, 3)).astype(np.float32)  # raw [0,1] RGB, as the paper
  refs = _endofast3r_reference(model, x)
  # The zero-shot checkpoint's head convs are the Endo-FASt3r head's initial weights.
  outs = jax.jit(net.clone(head='endofast3r').apply)(variables, jnp.asarray(x))
  assert len(outs) == 4
  for s, (out, ref) in enumerate(zip(outs, refs)):
    assert out.shape == (1, 256 // 2 ** s, 320 // 2 ** s, 1)
    assert ref.std() > 1e-3
    np.testing.assert_array_less(np.abs(np.asarray(out) - ref).max(), TOL * np.abs(ref).max())
