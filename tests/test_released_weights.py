"""The released Endo-FASt3r files (``best_weights_2025.zip``) through ``pretrained.endofast3r``,
against a PyTorch transcription of the reference's depth and pose wrappers.

Depth: HF transformers' DA V2 modules with the reference's ``Vector_MoRA(DoRA(Linear))`` on query
and value, under ``model_depth.`` (``Endo_FASt3r_depth``). Pose: mini-dust3r's CroCo blocks
wired as Reloc3r (tests/pose_torch_reference.py) with the same wrappers on every self-attention
``qkv`` and the axis-angle head. DoRA and MoRA are written here from docs/adapters.md, and
every adapter tensor is random and non-zero. Both are saved with ``torch.save`` in the released
naming (docs/adapters.md; the transformers 4.x hub names ``attention.attention.query``).
The default suite runs 4 DINOv2 blocks and 2 + 2 Reloc3r blocks at the real widths; the slow
test runs the full-size model of configs/scared.py.
"""

import copy
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip('torch')
transformers = pytest.importorskip('transformers')

from flax import traverse_util  # noqa: E402

from configs import scared  # noqa: E402
from endofast3r_jax import preflight, pretrained  # noqa: E402
from endofast3r_jax.errors import ConfigError  # noqa: E402
from endofast3r_jax.models import endofast3r as model_lib  # noqa: E402
from endofast3r_jax.weights import common  # noqa: E402
from endofast3r_jax.weights import endofast3r as released  # noqa: E402
from endofast3r_jax.weights.errors import CheckpointError  # noqa: E402
from tests.pose_torch_reference import (TorchDoRA, TorchReloc3r, TorchVectorMoRA,  # noqa: E402
                                        randomize_, train_adapters_)
from tests.test_flow_nets import (_hf_resnet18, _hf_to_torchvision, _reference_state_dict,  # noqa: E402
                                  _TorchDecoder)

nn = torch.nn
F = torch.nn.functional
TOL = 1e-4  # max |delta| <= TOL * max |reference|
HEIGHT, WIDTH = 256, 320  # the released model's input
POSE_SIZE = (64, 80)  # 4 x 5 patches in the reduced test


# ------------------------------------------------------------------ the reference's wrappers
def domora(linear: nn.Linear, rank: int) -> TorchVectorMoRA:
  """The reference's order: DoRAInitializer first, then VectorMoRAInitializer around it."""
  return TorchVectorMoRA(TorchDoRA(linear, rank), rank)


# ------------------------------------------------------------------ depth: Endo_FASt3r_depth
def _hf_depth_config(layers: int, width: int = 384, heads: int = 6, features: int = 64,
                     out_channels=(48, 96, 192, 384)) -> 'transformers.DepthAnythingConfig':
  """DA V2 Small's sizes (the keywords) at ``layers`` DINOv2 blocks."""
  backbone = transformers.Dinov2Config(
      hidden_size=width, num_hidden_layers=layers, num_attention_heads=heads, mlp_ratio=4,
      patch_size=14, image_size=518, layerscale_value=1.0,
      out_indices=[layers * (k + 1) // 4 for k in range(4)], apply_layernorm=True,
      reshape_hidden_states=False)
  return transformers.DepthAnythingConfig(
      backbone_config=backbone, reassemble_hidden_size=width,
      neck_hidden_sizes=list(out_channels), fusion_hidden_size=features, head_hidden_size=32,
      reassemble_factors=[4, 2, 1, 0.5], depth_estimation_type='relative', max_depth=1)


class TorchCustomisedDAM(nn.Module):
  """The reference's Customised_DAM: HF backbone (DoMoRA on query and value), neck, and the
  multi-scale head (conv1 -> bilinear align_corners -> conv2 -> ReLU -> conv3 -> sigmoid).
  ``sizes``: :func:`_hf_depth_config`'s keywords."""

  def __init__(self, layers: int, ranks: tuple[int, ...], seed: int, **sizes):
    super().__init__()
    torch.manual_seed(seed)
    hf = transformers.DepthAnythingForDepthEstimation(_hf_depth_config(layers, **sizes)).eval()
    with torch.no_grad():
      for p in hf.parameters():
        p.add_(0.02 * torch.randn_like(p))
      hf.head.conv3.weight.mul_(300.0)  # a sigmoid disparity that varies over the image
    self.backbone, self.neck, self.head = hf.backbone, hf.neck, hf.head
    for layer, rank in zip(self.backbone.encoder.layer, ranks, strict=True):
      layer.attention.q_proj = domora(layer.attention.q_proj, rank)
      layer.attention.v_proj = domora(layer.attention.v_proj, rank)

  def forward(self, pixels: torch.Tensor) -> list[torch.Tensor]:
    height, width = pixels.shape[2:]
    maps = self.backbone.forward_with_filtered_kwargs(pixels).feature_maps
    fused = self.neck(maps, height // 14, width // 14)
    disps = []
    for s in range(4):
      y = self.head.conv1(fused[3 - s])
      y = F.interpolate(y, (height // 2 ** s, width // 2 ** s), mode='bilinear',
                        align_corners=True)
      disps.append(torch.sigmoid(self.head.conv3(torch.relu(self.head.conv2(y)))))
    return disps


class TorchEndoFASt3rDepth(nn.Module):
  def __init__(self, layers: int, ranks: tuple[int, ...], seed: int = 0, **sizes):
    super().__init__()
    self.model_depth = TorchCustomisedDAM(layers, ranks, seed, **sizes)

  def forward(self, pixels: torch.Tensor) -> list[torch.Tensor]:
    return self.model_depth(pixels)


# transformers >= 5 module names -> the 4.x hub names of the released file.
_HF_V4_NAMES = (('.attention.q_proj.', '.attention.attention.query.'),
                ('.attention.k_proj.', '.attention.attention.key.'),
                ('.attention.v_proj.', '.attention.attention.value.'),
                ('.attention.o_proj.', '.attention.output.dense.'))


def released_depth_state(model: TorchEndoFASt3rDepth) -> dict[str, torch.Tensor]:
  state = {}
  for key, value in model.state_dict().items():
    for new, old in _HF_V4_NAMES:
      key = key.replace(new, old)
    state[key] = value.clone()
  return state


# ------------------------------------------------------------------ pose: Reloc3rX
def torch_reloc3rx(enc_depth: int, dec_depth: int, enc_ranks, dec_ranks, seed: int = 0,
                   **widths):
  """``widths``: TorchReloc3r's (enc_width, enc_heads, dec_width, ...; Reloc3r-512's default)."""
  model = TorchReloc3r('reloc3rx', enc_depth=enc_depth, dec_depth=dec_depth, **widths).eval()
  randomize_(model, seed)
  with torch.no_grad():  # rotations and translations of ~0.1 after the head's 0.001
    for layer in (model.pose_head.fc_t, model.pose_head.fc_rot):
      layer.weight.mul_(100.0)
      layer.bias.mul_(100.0)
  for blocks, ranks in ((model.enc_blocks, enc_ranks), (model.dec_blocks, dec_ranks)):
    for block, rank in zip(blocks, ranks, strict=True):
      block.attn.qkv = domora(block.attn.qkv, rank)
  return model


def _flow_states(seed: int) -> dict[str, dict[str, np.ndarray]]:
  """AF-SfMLearner-layout files of both flow networks (their parity: tests/test_flow_nets.py)."""
  states = {}
  for kind, prefix in (('optical_flow', 'position'), ('appearance_flow', 'transform')):
    states[f'{prefix}_encoder.pth'] = _hf_to_torchvision(_hf_resnet18(6, seed).state_dict())
    torch.manual_seed(seed + 1)
    states[f'{prefix}.pth'] = _reference_state_dict(_TorchDecoder(kind), kind)
  return states


def _config(full: bool):
  config = scared.get_config()
  if not full:
    config.model.depth.update(depth=4, out_indices=(0, 1, 2, 3))
    config.model.depth.adapter.ranks = (14, 12, 10, 8)
    pose = config.model.pose
    pose.update(enc_depth=2, dec_depth=2)
    pose.adapter_encoder.ranks = (20, 18)
    pose.adapter_decoder.ranks = (14, 12)
  return config


def _build(folder, full: bool):
  """Torch models at the config's sizes, saved as the released folder."""
  config = _config(full)
  depth_cfg, pose_cfg = config.model.depth, config.model.pose
  depth = TorchEndoFASt3rDepth(depth_cfg.depth or 12, tuple(depth_cfg.adapter.ranks)).eval()
  train_adapters_(depth, seed=1)
  pose = torch_reloc3rx(pose_cfg.enc_depth, pose_cfg.dec_depth,
                        tuple(pose_cfg.adapter_encoder.ranks),
                        tuple(pose_cfg.adapter_decoder.ranks))
  train_adapters_(pose, seed=2)
  torch.save(released_depth_state(depth), folder / 'depth_model.pth')
  torch.save(pose.state_dict(), folder / 'pose.pth')
  for name, state in _flow_states(seed=3).items():
    torch.save({k: torch.from_numpy(v) for k, v in state.items()}, folder / name)
  return config, depth, pose


@pytest.fixture(scope='module')
def release(tmp_path_factory):
  folder = tmp_path_factory.mktemp('best_weights_2025')
  config, depth, pose = _build(folder, full=False)
  return folder, config, depth, pose


def _relative_error(ours, ref) -> float:
  return float(np.max(np.abs(np.asarray(ours) - ref)) / np.max(np.abs(ref)))


def _without_adapters(params: dict) -> dict:
  """The same tree with every adapter as the identity (the frozen W0 only)."""
  flat = traverse_util.flatten_dict(params, sep='/')
  flat = {k: jnp.zeros_like(v) if '/adapter/' in k else v for k, v in flat.items()}
  return traverse_util.unflatten_dict(flat, sep='/')


def _check_depth(model, variables, torch_depth, rng) -> None:
  x = rng.uniform(0, 1, (1, HEIGHT, WIDTH, 3)).astype(np.float32)
  with torch.no_grad():
    refs = [d.permute(0, 2, 3, 1).numpy() for d in torch_depth(torch.from_numpy(x).permute(0, 3, 1, 2))]
  disparities = jax.jit(lambda v, x: model.apply(v, x, method='disparities'))
  outs = disparities(variables, jnp.asarray(x))
  plain = disparities({**variables, 'params': {**variables['params'], 'depth': _without_adapters(
      variables['params']['depth'])}}, jnp.asarray(x))
  for s, (out, ref, unadapted) in enumerate(zip(outs, refs, plain, strict=True)):
    assert out.shape == ref.shape == (1, HEIGHT // 2 ** s, WIDTH // 2 ** s, 1)
    assert ref.std() > 1e-3
    err = _relative_error(out, ref)
    print(f'disp{s}: max|Δ|/max|ref| = {err:.2e}')
    assert err <= TOL, f'disp{s}: {err:.3g}'
    assert _relative_error(unadapted, ref) > 10 * TOL  # the loaded adapters matter


def _check_pose(model, variables, torch_pose, size, rng) -> None:
  views = rng.uniform(-1, 1, (2, 1, 3) + size).astype(np.float32)
  with torch.no_grad():
    _, ref_tokens, ref_pose = (t.numpy() for t in torch_pose(*map(torch.from_numpy, views)))
  pose_apply = jax.jit(lambda p, a, b: model.pose.apply({'params': p}, a, b))
  nhwc = [jnp.asarray(v.transpose(0, 2, 3, 1)) for v in views]
  out = pose_apply(variables['params']['pose'], *nhwc)
  plain = pose_apply(_without_adapters(variables['params']['pose']), *nhwc)
  eye = np.eye(4, dtype=np.float32)
  tokens = np.asarray(out['tokens'][1])
  assert tokens.shape == ref_tokens.shape
  for name, ours, ref in (('view-2 tokens', tokens, ref_tokens),
                          ('pose - I', np.asarray(out['pose']) - eye, ref_pose - eye)):
    err = _relative_error(ours, ref)
    print(f'{name}: max|Δ|/max|ref| = {err:.2e}')
    assert err <= TOL, f'{name}: {err:.3g}'
  assert np.abs(ref_pose[:, :3, 3]).max() > 0.01  # a pose far from the identity
  assert _relative_error(np.asarray(plain['pose']) - eye, ref_pose - eye) > 10 * TOL


def test_released_model_matches_the_reference_wrappers(release, rng):
  folder, config, torch_depth, torch_pose = release
  model, variables = pretrained.endofast3r(folder, config)
  _check_depth(model, variables, torch_depth, rng)
  _check_pose(model, variables, torch_pose, POSE_SIZE, rng)
  # The flow networks come from their files (OIHW -> HWIO; running statistics).
  encoder = common.read_state_dict(folder / 'position_encoder.pth')
  flow = variables['params']['optical_flow']['encoder']
  np.testing.assert_array_equal(flow['conv1']['kernel'],
                                encoder['encoder.conv1.weight'].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(
      variables['batch_stats']['appearance_flow']['encoder']['layer4_1']['bn2']['mean'],
      common.read_state_dict(folder / 'transform_encoder.pth')['encoder.layer4.1.bn2.running_mean'])


def test_init_from_fills_every_network_from_the_folder(release):
  folder, config, _, _ = release
  model = model_lib.build_model(config)
  shapes = jax.eval_shape(lambda r: model_lib.init_variables(model, r, config),
                          jax.random.PRNGKey(0))
  template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
  loaded = pretrained.load_pretrained(template, config.model, str(folder))
  pose = common.read_state_dict(folder / 'pose.pth')
  np.testing.assert_array_equal(loaded['params']['pose']['head']['fc_rot']['kernel'],
                                pose['pose_head.fc_rot.weight'].T)
  m = pose['dec_blocks.1.attn.qkv.lora_A.weight']
  np.testing.assert_array_equal(
      loaded['params']['pose']['dec_blocks_1']['attn']['qkv']['adapter']['mora_m'], m.T)
  assert set(loaded['params']) == set(model_lib.NETWORKS)


def _depth_template(config):
  model = model_lib.build_model(config)
  shapes = jax.eval_shape(lambda r: model_lib.init_variables(model, r, config),
                          jax.random.PRNGKey(0))
  return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes['params'])


@pytest.mark.parametrize('edit,named', [
    ('missing', r'missing keys \(1\): model_depth\.backbone\.encoder\.layer\.1\.attention\.'
                r'attention\.value\.lora_A\.weight'),
    ('missing_plain', r'missing keys \(1\): model_depth\.head\.conv2\.bias'),
    ('extra', r'unexpected keys \(1\): model_depth\.neck\.extra\.weight'),
    ('extra_adapter', r'unexpected keys \(1\): model_depth\.backbone\.encoder\.layer\.0\.'
                      r'attention\.attention\.key\.lora_A\.weight'),
    ('shape', r'shape mismatches \(2\): model_depth\.backbone\.encoder\.layer\.2\.attention\.'
              r'attention\.query\.base_layer\.lora_A -> backbone/blocks_2/attn/query/adapter/'
              r'lora_a: file \(384, 9\) vs model \(384, 10\)'),
])
def test_depth_file_errors_name_the_key(release, edit, named):
  folder, config, _, _ = release
  state = common.read_state_dict(folder / 'depth_model.pth')
  p = 'model_depth.backbone.encoder.layer'
  if edit == 'missing':
    del state[f'{p}.1.attention.attention.value.lora_A.weight']
  elif edit == 'missing_plain':
    del state['model_depth.head.conv2.bias']
  elif edit == 'extra':
    state['model_depth.neck.extra.weight'] = np.zeros(3, np.float32)
  elif edit == 'extra_adapter':
    state[f'{p}.0.attention.attention.key.lora_A.weight'] = np.zeros((4, 4), np.float32)
  else:  # rank 9 where the model has 10 (a consistent DoRA pair)
    q = f'{p}.2.attention.attention.query.base_layer'
    state[f'{q}.lora_A'], state[f'{q}.lora_B'] = state[f'{q}.lora_A'][:9], state[f'{q}.lora_B'][:, :9]
  template = _depth_template(config)['depth']
  with pytest.raises(CheckpointError, match=named):
    released.fill_released(template, state, released.DEPTH_NAMING, 'depth_model.pth')


def test_pose_file_errors_name_the_key(release):
  folder, config, _, _ = release
  state = common.read_state_dict(folder / 'pose.pth')
  state['pose_head.fc_rot.weight'] = np.zeros((9, 1024), np.float32)  # Reloc3r's 9-D head
  state['pose_head.fc_rot.bias'] = np.zeros(9, np.float32)
  del state['enc_blocks.0.attn.qkv.base_layer.weight_m']
  state['dec_blocks.0.attn.qkv.base_layer.extra'] = np.zeros(1, np.float32)
  template = _depth_template(config)['pose']
  with pytest.raises(CheckpointError) as info:
    released.fill_released(template, state, released.POSE_NAMING, 'pose.pth')
  message = str(info.value)
  assert 'pose_head.fc_rot.weight -> head/fc_rot/kernel: file (1024, 9) vs model (1024, 3)' in message
  assert 'missing keys (1): enc_blocks.0.attn.qkv.base_layer.weight_m' in message
  assert 'unexpected keys (1): dec_blocks.0.attn.qkv.base_layer.extra' in message


def test_a_missing_file_is_named_before_anything_is_read(release, tmp_path):
  folder, config, _, _ = release
  partial = tmp_path / 'weights'
  shutil.copytree(folder, partial)
  (partial / 'transform.pth').unlink()
  with pytest.raises(CheckpointError, match=r'weights/transform\.pth not found'):
    pretrained.endofast3r(partial, config)
  [problem] = preflight.checkpoint_problems(config.model, str(partial))
  assert problem.startswith(f'init_from: {partial / "transform.pth"} not found')
  assert preflight.checkpoint_problems(config.model, str(folder)) == []
  config = copy.deepcopy(config)
  config.model.pose.checkpoint = str(folder / 'pose.pth')
  [problem] = preflight.checkpoint_problems(config.model, str(folder))
  assert problem.startswith('model.pose.checkpoint: leave empty with init_from')
  with pytest.raises(ConfigError, match='model.pose.checkpoint'):
    pretrained.load_pretrained({}, config.model, str(folder))


@pytest.mark.slow
def test_full_size_released_model_matches_the_reference_wrappers(tmp_path, rng):
  _, torch_depth, torch_pose = _build(tmp_path, full=True)
  model, variables = pretrained.endofast3r(tmp_path)  # configs/scared.py
  _check_depth(model, variables, torch_depth, rng)
  _check_pose(model, variables, torch_pose, (400, 512), rng)
