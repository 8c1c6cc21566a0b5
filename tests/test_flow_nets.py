"""ResNet-18 encoder and AF-SfMLearner decoders vs PyTorch references on the same weights.

The encoder reference is transformers' ``ResNetModel`` (basic blocks, depths [2, 2, 2, 2]): a
ResNet-18 without torchvision. Its state dict is renamed to the torchvision / AF-SfMLearner
layout and goes through the real importer. The decoder reference is a small torch transcription
of Monodepth2's decoder skeleton written here.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip('torch')
transformers = pytest.importorskip('transformers')
nn_t = torch.nn
F = torch.nn.functional

from endofast3r_jax.models.flow import DECODER_CHANNELS, FlowDecoder  # noqa: E402
from endofast3r_jax.models.resnet import ENCODER_CHANNELS, ResNetEncoder  # noqa: E402
from endofast3r_jax.weights import af_sfmlearner, common  # noqa: E402

H, W = 64, 96


def _hf_resnet18(num_channels: int, seed: int = 0, width: int = ENCODER_CHANNELS[0]):
  """ResNet-18 (``width`` is the stem's, 64 in ResNet-18; the stages double it)."""
  torch.manual_seed(seed)
  config = transformers.ResNetConfig(num_channels=num_channels, embedding_size=width,
                                     hidden_sizes=[width, 2 * width, 4 * width, 8 * width],
                                     depths=[2, 2, 2, 2], layer_type='basic')
  model = transformers.ResNetModel(config)
  with torch.no_grad():  # non-trivial BN affine params and running statistics
    for module in model.modules():
      if isinstance(module, nn_t.BatchNorm2d):
        module.weight.uniform_(0.5, 1.5)
        module.bias.uniform_(-0.2, 0.2)
        module.running_mean.uniform_(-0.2, 0.2)
        module.running_var.uniform_(0.5, 2.0)
  return model.eval()


def _hf_to_torchvision(state: dict) -> dict:
  """Rename transformers ResNet keys to AF-SfMLearner's ``encoder.*`` (torchvision) keys."""
  out = {}
  for key, value in state.items():
    new = key
    new = new.replace('embedder.embedder.convolution', 'conv1')
    new = new.replace('embedder.embedder.normalization', 'bn1')
    m = re.match(r'encoder\.stages\.(\d)\.layers\.(\d)\.(.*)', new)
    if m:
      rest = m.group(3)
      rest = (rest.replace('layer.0.convolution', 'conv1').replace('layer.0.normalization', 'bn1')
              .replace('layer.1.convolution', 'conv2').replace('layer.1.normalization', 'bn2')
              .replace('shortcut.convolution', 'downsample.0')
              .replace('shortcut.normalization', 'downsample.1'))
      new = f'layer{int(m.group(1)) + 1}.{m.group(2)}.{rest}'
    out['encoder.' + new] = value.detach().numpy()
  return out


def _hf_features(model, x: np.ndarray) -> list[np.ndarray]:
  captured = {}
  hook = model.embedder.embedder.register_forward_hook(
      lambda mod, inp, out: captured.setdefault('stem', out))
  with torch.no_grad():
    out = model(torch.from_numpy(x).permute(0, 3, 1, 2), output_hidden_states=True)
  hook.remove()
  feats = [captured['stem']] + list(out.hidden_states[1:])
  return [f.permute(0, 2, 3, 1).numpy() for f in feats]


def _template(model, *args) -> dict:
  """Zero-filled variables of the model's shapes, without compiling an initialiser."""
  shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), *args))
  return jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)


def _encoder_variables(model: ResNetEncoder, state: dict, num_images: int, x) -> dict:
  template = _template(model, x)
  params, stats = af_sfmlearner.convert_encoder_state_dict(state, num_images)
  return {'params': common.fill_params(template['params'], params, 'test'),
          'batch_stats': common.fill_params(template['batch_stats'], stats, 'test')}


@pytest.mark.parametrize('num_images', [1, 2])
def test_resnet18_encoder_matches_transformers(num_images, rng):
  ref = _hf_resnet18(3 * num_images)
  x = rng.random((2, H, W, 3 * num_images), dtype=np.float32)
  model = ResNetEncoder(num_input_images=num_images)
  variables = _encoder_variables(model, _hf_to_torchvision(ref.state_dict()), num_images, x)
  ours = model.apply(variables, jnp.asarray(x))
  expected = _hf_features(ref, x)
  assert [f.shape[-1] for f in ours] == list(ENCODER_CHANNELS)
  for level, (a, b) in enumerate(zip(ours, expected)):
    assert a.shape == b.shape, level
    np.testing.assert_allclose(np.asarray(a), b, atol=1e-4, rtol=1e-4, err_msg=f'level {level}')


def test_batchnorm_train_mode_matches_torch_running_stats(rng):
  """Batch statistics in training and torch's momentum-0.1, unbiased running-variance update."""
  ref = _hf_resnet18(6).train()
  x = rng.random((2, H, W, 6), dtype=np.float32)
  model = ResNetEncoder(num_input_images=2)
  variables = _encoder_variables(model, _hf_to_torchvision(ref.state_dict()), 2, x)
  ours, updated = model.apply(variables, jnp.asarray(x), train=True, mutable=['batch_stats'])
  expected = _hf_features(ref, x)
  np.testing.assert_allclose(np.asarray(ours[-1]), expected[-1], atol=1e-4, rtol=1e-4)
  stem = ref.embedder.embedder.normalization
  np.testing.assert_allclose(updated['batch_stats']['bn1']['mean'], stem.running_mean.numpy(),
                             atol=1e-6)
  np.testing.assert_allclose(updated['batch_stats']['bn1']['var'], stem.running_var.numpy(),
                             rtol=1e-5)


def test_stacked_calls_equal_successive_torch_calls(rng):
  """calls=2 on [x1; x2] = torch's two training-mode calls on x1 then x2: each half with its
  own batch statistics, and every BN's running averages advanced twice, in that order."""
  ref = _hf_resnet18(6).train()
  x1, x2 = (rng.random((2, H, W, 6), dtype=np.float32) for _ in range(2))
  model = ResNetEncoder(num_input_images=2)
  variables = _encoder_variables(model, _hf_to_torchvision(ref.state_dict()), 2, x1)
  ours, updated = model.apply(variables, jnp.concatenate([x1, x2]), train=True, calls=2,
                              mutable=['batch_stats'])
  expected = [_hf_features(ref, x)[-1] for x in (x1, x2)]
  np.testing.assert_allclose(np.asarray(ours[-1]), np.concatenate(expected), atol=1e-4,
                             rtol=1e-4)
  torch_stats = _hf_to_torchvision(ref.state_dict())
  ours_stats = updated['batch_stats']
  for name, torch_name in (('bn1', 'bn1'), ('layer4_1/bn2', 'layer4.1.bn2'),
                           ('layer2_0/downsample_bn', 'layer2.0.downsample.1')):
    node = ours_stats
    for part in name.split('/'):
      node = node[part]
    np.testing.assert_allclose(node['mean'], torch_stats[f'encoder.{torch_name}.running_mean'],
                               atol=1e-6, err_msg=name)
    np.testing.assert_allclose(node['var'], torch_stats[f'encoder.{torch_name}.running_var'],
                               rtol=1e-5, err_msg=name)
  with pytest.raises(ValueError, match='does not split into 3 calls'):
    model.apply(variables, jnp.concatenate([x1, x2]), train=True, calls=3,
                mutable=['batch_stats'])


def test_conv1_duplicate_and_halve_from_one_image_weights(rng):
  """A 3-channel (ImageNet) conv1 in a 2-image encoder acts on the mean of the two images."""
  ref = _hf_resnet18(3)
  state = _hf_to_torchvision(ref.state_dict())
  a = rng.random((1, H, W, 3), dtype=np.float32)
  b = rng.random((1, H, W, 3), dtype=np.float32)
  pair = np.concatenate([a, b], axis=-1)
  model = ResNetEncoder(num_input_images=2)
  variables = _encoder_variables(model, state, 2, pair)
  ours = model.apply(variables, jnp.asarray(pair))[0]
  expected = _hf_features(ref, (a + b) / 2)[0]
  np.testing.assert_allclose(np.asarray(ours), expected, atol=1e-4, rtol=1e-4)


class _TorchDecoder(nn_t.Module):
  """Monodepth2's decoder skeleton, transcribed from docs/objective.md (reference for the test)."""

  def __init__(self, kind: str, enc: tuple[int, ...] = ENCODER_CHANNELS,
               dec: tuple[int, ...] = DECODER_CHANNELS):
    super().__init__()
    self.kind = kind
    layers = []
    for i in range(4, -1, -1):
      layers.append(nn_t.Conv2d(enc[-1] if i == 4 else dec[i + 1], dec[i], 3))
      layers.append(nn_t.Conv2d(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i], 3))
    out = 2 if kind == 'optical_flow' else 3
    pad = 1 if kind == 'optical_flow' else 0
    layers += [nn_t.Conv2d(dec[s], out, 3, padding=pad) for s in range(4)]
    self.decoder = nn_t.ModuleList(layers)

  def forward(self, feats):
    block = lambda conv, x: F.elu(conv(F.pad(x, (1, 1, 1, 1), mode='reflect')))
    outputs = {}
    x = feats[-1]
    for i in range(4, -1, -1):
      x = block(self.decoder[2 * (4 - i)], x)
      x = F.interpolate(x, scale_factor=2, mode='nearest')
      if i > 0:
        x = torch.cat([x, feats[i - 1]], 1)
      x = block(self.decoder[2 * (4 - i) + 1], x)
      if i < 4:
        head = self.decoder[10 + i]
        outputs[i] = (head(x) if self.kind == 'optical_flow'
                      else torch.tanh(head(F.pad(x, (1, 1, 1, 1), mode='reflect'))))
    return [outputs[s] for s in range(4)]


def _reference_state_dict(decoder: _TorchDecoder, kind: str) -> dict:
  """The key layout of AF-SfMLearner's saved decoders (ConvBlock.conv.conv / Conv3x3.conv)."""
  state = {}
  for key, value in decoder.state_dict().items():
    index = int(key.split('.')[1])
    leaf = key.split('.')[-1]
    if index < 10:
      name = f'decoder.{index}.conv.conv.{leaf}'
    else:
      name = f'decoder.{index}.{leaf}' if kind == 'optical_flow' else f'decoder.{index}.conv.{leaf}'
    state[name] = value.numpy()
  return state


@pytest.mark.parametrize('kind', ['optical_flow', 'appearance_flow'])
def test_decoder_matches_torch(kind, rng):
  torch.manual_seed(1)
  ref = _TorchDecoder(kind).eval()
  with torch.no_grad():  # the flow head's real init (1e-5) would make the comparison vacuous
    for head in ref.decoder[10:]:
      head.weight.normal_(0, 0.05)
  sizes = [(H // 2**k, W // 2**k) for k in range(1, 6)]
  feats = [rng.standard_normal((2, h, w, c), dtype=np.float32)
           for (h, w), c in zip(sizes, ENCODER_CHANNELS)]
  with torch.no_grad():
    expected = ref([torch.from_numpy(f).permute(0, 3, 1, 2) for f in feats])
  model = FlowDecoder(kind)
  template = _template(model, feats)
  params = af_sfmlearner.convert_decoder_state_dict(_reference_state_dict(ref, kind), kind)
  variables = {'params': common.fill_params(template['params'], params, 'test')}
  ours = model.apply(variables, [jnp.asarray(f) for f in feats])
  for s in range(4):
    want = expected[s].permute(0, 2, 3, 1).numpy()
    assert ours[s].shape == (2, H // 2**s, W // 2**s, 2 if kind == 'optical_flow' else 3)
    np.testing.assert_allclose(np.asarray(ours[s]), want, atol=1e-4, rtol=1e-4, err_msg=f's={s}')


def test_import_reports_missing_and_mismatched_keys(rng):
  ref = _TorchDecoder('appearance_flow')
  state = _reference_state_dict(ref, 'appearance_flow')
  del state['decoder.3.conv.conv.bias']
  params = af_sfmlearner.convert_decoder_state_dict(state, 'appearance_flow')
  feats = [np.zeros((1, H // 2**k, W // 2**k, c), np.float32)
           for k, c in zip(range(1, 6), ENCODER_CHANNELS)]
  template = _template(FlowDecoder('appearance_flow'), feats)
  with pytest.raises(Exception, match='upconv_3_1/conv/bias'):
    common.fill_params(template['params'], params, 'transform.pth')
