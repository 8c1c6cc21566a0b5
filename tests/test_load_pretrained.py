"""``pretrained.load_pretrained`` end to end: checkpoint files of all four families, written
by independent torch code in their own namings, into the full parameter tree with fresh adapters.

- Depth Anything V2: a transformers ``DepthAnythingForDepthEstimation`` saved with
  ``save_pretrained`` (HF safetensors), and the original repository's modules
  (``jkp-depth-anything-v2``: DINOv2 + DPTHead) saved with ``torch.save`` (the ``.pth`` naming);
- Reloc3r: mini-dust3r's CroCo blocks wired as Reloc3r (tests/pose_torch_reference.py), ``.pth``;
- AF-SfMLearner: transformers' ResNet-18 renamed to torchvision keys and the Monodepth2 decoders
  of tests/test_flow_nets.py, the four ``.pth`` files.

Checked: every loaded leaf equals its file tensor in the Flax layout (nothing is left at random
init), every adapter starts as the identity (the adapted layer's output is bitwise the plain
layer's), and a missing or mis-shaped key is named in the error.
"""

import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util
from safetensors.numpy import save_file

torch = pytest.importorskip('torch')
transformers = pytest.importorskip('transformers')

from configs import scared  # noqa: E402
from endofast3r_jax import adapters as A  # noqa: E402
from endofast3r_jax import pretrained  # noqa: E402
from endofast3r_jax.models import endofast3r as model_lib  # noqa: E402
from endofast3r_jax.training import partition  # noqa: E402
from endofast3r_jax.weights import af_sfmlearner, common  # noqa: E402
from endofast3r_jax.weights import depth_anything as da_weights  # noqa: E402
from endofast3r_jax.weights import reloc3r as reloc3r_weights  # noqa: E402
from endofast3r_jax.weights.errors import CheckpointError  # noqa: E402
from tests.pose_torch_reference import TorchReloc3r, randomize_  # noqa: E402
from tests.test_flow_nets import (_hf_resnet18, _hf_to_torchvision, _reference_state_dict,  # noqa: E402
                                  _TorchDecoder)

DEPTH = dict(width=64, depth=4, num_heads=2, features=16, out_channels=(8, 8, 16, 16),
             out_indices=(0, 1, 2, 3))
POSE = dict(enc_width=64, enc_depth=2, enc_heads=2, dec_width=32, dec_depth=2, dec_heads=2,
            head_width=32)
FLOW_FILES = {'optical_flow': ('position_encoder', 'position'),
              'appearance_flow': ('transform_encoder', 'transform')}


def _config(files, networks=('depth', 'pose', 'optical_flow', 'appearance_flow'), depth='hf'):
  """configs/scared.py (DoMoRA, Reloc3rX, the paper's partition) at the files' sizes."""
  config = scared.get_config()
  config.data.height, config.data.width = 64, 96
  config.model.allow_random_init = True  # only for the networks a test leaves out
  config.model.depth.update(**DEPTH)
  config.model.depth.adapter.ranks = (8, 8, 6, 6)
  config.model.pose.update(**POSE)
  config.model.pose.adapter_encoder.ranks = (6, 4)
  config.model.pose.adapter_decoder.ranks = (4, 4)
  if 'depth' in networks:
    config.model.depth.checkpoint = str(files[depth])
  if 'pose' in networks:
    config.model.pose.checkpoint = str(files['pose'])
  for network, names in FLOW_FILES.items():
    if network in networks:
      for field, name in zip(('{}_encoder_checkpoint', '{}_checkpoint'), names):
        config.model.flow[field.format(names[1])] = str(files[name])
  return config


def _hf_depth(path):
  torch.manual_seed(0)
  backbone = transformers.Dinov2Config(
      hidden_size=DEPTH['width'], num_hidden_layers=DEPTH['depth'],
      num_attention_heads=DEPTH['num_heads'], patch_size=14, image_size=518,
      out_indices=[1, 2, 3, 4], apply_layernorm=True, reshape_hidden_states=False)
  config = transformers.DepthAnythingConfig(
      backbone_config=backbone, reassemble_hidden_size=DEPTH['width'],
      neck_hidden_sizes=list(DEPTH['out_channels']), fusion_hidden_size=DEPTH['features'],
      head_hidden_size=32, reassemble_factors=[4, 2, 1, 0.5], depth_estimation_type='relative',
      max_depth=1)
  model = transformers.DepthAnythingForDepthEstimation(config)
  with torch.no_grad():
    for p in model.parameters():  # no zero or one left: every leaf is told apart from init
      p.add_(0.05 * torch.randn_like(p))
  model.save_pretrained(path)
  return path / 'model.safetensors'


def _original_depth(path):
  """The original repository's DINOv2 and DPTHead at the test sizes (its own key names)."""
  from tests.test_depth_original import _import_original  # pylint: disable=g-import-not-at-top
  dpt = _import_original()
  dinov2 = importlib.import_module('depth_anything_v2.dinov2')
  torch.manual_seed(1)
  backbone = dinov2.DinoVisionTransformer(
      img_size=518, patch_size=14, embed_dim=DEPTH['width'], depth=DEPTH['depth'],
      num_heads=DEPTH['num_heads'], mlp_ratio=4, init_values=1.0, ffn_layer='mlp',
      block_chunks=0, num_register_tokens=0, interpolate_antialias=False,
      interpolate_offset=0.1,
      block_fn=functools.partial(dinov2.Block, attn_class=dinov2.MemEffAttention))
  head = dpt.DPTHead(DEPTH['width'], DEPTH['features'], False,
                     out_channels=list(DEPTH['out_channels']))
  state = {f'pretrained.{k}': v for k, v in backbone.state_dict().items()}
  state.update({f'depth_head.{k}': v for k, v in head.state_dict().items()})
  state = {k: v + 0.05 * torch.randn_like(v) for k, v in state.items()}
  torch.save(state, path)
  return path


@pytest.fixture(scope='module')
def files(tmp_path_factory):
  root = tmp_path_factory.mktemp('pretrained')
  out = {'hf': _hf_depth(root / 'hf'), 'original': _original_depth(root / 'vits.pth')}
  pose = TorchReloc3r('reloc3r', **POSE)
  randomize_(pose, seed=2)
  out['pose'] = root / 'Reloc3r-512.pth'
  torch.save(pose.state_dict(), out['pose'])
  for seed, (network, (encoder, decoder)) in enumerate(FLOW_FILES.items(), start=3):
    torch.manual_seed(seed)
    states = {encoder: _hf_to_torchvision(_hf_resnet18(6, seed).state_dict()),
              decoder: _reference_state_dict(_TorchDecoder(network), network)}
    for name, state in states.items():
      out[name] = root / f'{name}.pth'
      torch.save({k: torch.from_numpy(v) for k, v in state.items()}, out[name])
  return out


@pytest.fixture(scope='module')
def fresh():
  """What train_and_evaluate passes in: the full tree's shapes, the depth network initialised
  (its adapters are kept; the other three are filled or re-made by the loader)."""
  config = _config({}, networks=())
  model = model_lib.build_model(config)
  shapes = jax.eval_shape(lambda r: model_lib.init_variables(model, r, config),
                          jax.random.PRNGKey(0))
  variables = jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape), shapes)
  depth = jax.jit(model.depth.init)(jax.random.PRNGKey(1), jnp.zeros((1, 28, 42, 3)))
  variables['params']['depth'] = jax.tree.map(np.asarray, depth['params'])
  return variables


def _flat(tree):
  return traverse_util.flatten_dict(jax.tree.map(np.asarray, tree), sep='/')


def _assert_loaded(loaded, expected, what, fresh_prefixes=()):
  """Every leaf of ``loaded`` equals ``expected``'s, except the adapter leaves and those under
  ``fresh_prefixes``, which the files do not hold."""
  from_file = {k: v for k, v in loaded.items()
               if '/adapter/' not in k and not k.startswith(tuple(fresh_prefixes))}
  assert from_file.keys() == expected.keys(), (what, sorted(from_file.keys() ^ expected.keys()))
  for k, v in from_file.items():
    assert v.dtype == np.float32, (what, k)
    np.testing.assert_array_equal(v, expected[k], err_msg=f'{what}: {k}')


def _assert_identity_adapters(params, specs_by_prefix, rng):
  """Each adapted projection, with its loaded W0 and fresh adapter, is bitwise the plain Dense."""
  flat = _flat(params)
  prefixes = sorted({k.split('/adapter/')[0] for k in flat if '/adapter/' in k})
  assert prefixes
  for prefix in prefixes:
    node = {'kernel': flat[f'{prefix}/kernel'], 'bias': flat[f'{prefix}/bias'],
            'adapter': {k.split('/adapter/')[1]: v for k, v in flat.items()
                        if k.startswith(f'{prefix}/adapter/')}}
    assert np.abs(node['adapter']['lora_a']).max() > 0, prefix  # a real init, not zeros
    spec = specs_by_prefix(prefix)
    x = jnp.asarray(rng.standard_normal((3, node['kernel'].shape[0])), jnp.float32)
    d_out = node['kernel'].shape[1]
    adapted = A.AdaptedDense(d_out, spec).apply({'params': node}, x)
    plain = A.AdaptedDense(d_out).apply(
        {'params': {'kernel': node['kernel'], 'bias': node['bias']}}, x)
    np.testing.assert_array_equal(np.asarray(adapted), np.asarray(plain), err_msg=prefix)


def _block_spec(config_adapter, width_in, width_out, prefix):
  """The AdapterSpec of block ``i`` in ``prefix`` (…blocks_{i}/…)."""
  i = int(prefix.split('blocks_')[1].split('/')[0])
  return A.block_specs(width_in, width_out, **config_adapter)[i]


@pytest.fixture(scope='module')
def loaded(files, fresh):
  """All four files loaded into ``fresh`` (configs/scared.py's model at the files' sizes)."""
  return pretrained.load_pretrained(fresh, _config(files).model)


def test_all_four_families_fill_the_full_tree(files, fresh, loaded, rng):
  config = _config(files)
  assert set(loaded['params']) == set(model_lib.NETWORKS)
  assert set(loaded['batch_stats']) == {'optical_flow', 'appearance_flow'}

  # Depth Anything V2 (HF file); its fresh adapters are the init passed in.
  state = common.read_state_dict(files['hf'])
  converted, _ = da_weights.convert_depth_anything_state_dict(state)
  depth = _flat(loaded['params']['depth'])
  _assert_loaded(depth, converted, 'depth (hf)')
  np.testing.assert_array_equal(  # the layout, independently of the importer
      depth['backbone/blocks_1/attn/value/kernel'],
      state['backbone.encoder.layer.1.attention.attention.value.weight'].T)
  initial = _flat(fresh['params']['depth'])
  for k in (k for k in depth if '/adapter/' in k):
    np.testing.assert_array_equal(depth[k], initial[k], err_msg=k)
  dcfg = config.model.depth
  _assert_identity_adapters(loaded['params']['depth'], functools.partial(
      _block_spec, dcfg.adapter, DEPTH['width'], DEPTH['width']), rng)

  # Reloc3r: every file tensor but the 9-D head, which Reloc3rX replaces with a fresh one.
  state = common.read_state_dict(files['pose'])
  converted = reloc3r_weights.convert_reloc3r_state_dict(state)
  pose = _flat(loaded['params']['pose'])
  _assert_loaded(pose, {k: v for k, v in converted.items() if not k.startswith('head/')},
                 'pose', fresh_prefixes=('head/',))
  np.testing.assert_array_equal(pose['enc_blocks_1/attn/qkv/kernel'],
                                state['enc_blocks.1.attn.qkv.weight'].T)
  assert pose['head/fc_rot/kernel'].shape == (POSE['head_width'], 3)
  assert np.abs(pose['head/fc_rot/kernel']).max() > 0
  pcfg = config.model.pose

  def pose_spec(prefix):
    if prefix.startswith('enc_'):
      return _block_spec(pcfg.adapter_encoder, POSE['enc_width'], 3 * POSE['enc_width'], prefix)
    return _block_spec(pcfg.adapter_decoder, POSE['dec_width'], 3 * POSE['dec_width'], prefix)

  _assert_identity_adapters(loaded['params']['pose'], pose_spec, rng)

  # AF-SfMLearner: params and BatchNorm statistics of both flow networks.
  for network, (encoder, decoder) in FLOW_FILES.items():
    enc = common.read_state_dict(files[encoder])
    params, stats = af_sfmlearner.convert_flow_net(enc, common.read_state_dict(files[decoder]),
                                                   network)
    _assert_loaded(_flat(loaded['params'][network]), params, network)
    _assert_loaded(_flat(loaded['batch_stats'][network]), stats, f'{network} batch_stats')
    np.testing.assert_array_equal(loaded['params'][network]['encoder']['layer2_0']['conv1']['kernel'],
                                  enc['encoder.layer2.0.conv1.weight'].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(loaded['batch_stats'][network]['encoder']['bn1']['var'],
                                  enc['encoder.bn1.running_var'])


def test_overwritten_by_load_marks_exactly_what_the_files_replace(files, fresh, loaded):
  """``overwritten_by_load`` (the leaves whose random init a run skips): with every marked leaf
  a NaN placeholder, loading gives the same tree as from the initialised one; every unmarked
  leaf (the depth adapters) comes through as passed in."""
  config = _config(files)
  overwritten = pretrained.overwritten_by_load(config.model)
  names = [partition.path_str(path) for path, _ in jax.tree_util.tree_flatten_with_path(fresh)[0]]
  marked = {name for name in names if overwritten(name)}
  assert marked and all('/adapter/' in n for n in set(names) - marked), set(names) - marked
  placeholders = jax.tree_util.tree_map_with_path(
      lambda path, x: (np.broadcast_to(np.array(np.nan, x.dtype), x.shape)
                       if partition.path_str(path) in marked
                       else x), fresh)
  expected = _flat(loaded)
  from_placeholders = _flat(pretrained.load_pretrained(placeholders, config.model))
  assert from_placeholders.keys() == expected.keys()
  for k, v in from_placeholders.items():
    np.testing.assert_array_equal(v, expected[k], err_msg=k)
  initial = _flat(fresh)
  for k in set(names) - marked:
    np.testing.assert_array_equal(from_placeholders[k], initial[k], err_msg=k)
  assert not pretrained.overwritten_by_load(_config({}, networks=()).model)('params/depth/x')


def test_original_depth_pth_fills_the_depth_network(files, fresh, rng):
  config = _config(files, networks=('depth',), depth='original')
  loaded = pretrained.load_pretrained(fresh, config.model)
  state = common.read_state_dict(files['original'])
  assert da_weights.detect_naming(state) == 'original'
  converted, _ = da_weights.convert_depth_anything_state_dict(state)
  depth = _flat(loaded['params']['depth'])
  _assert_loaded(depth, converted, 'depth (original)')
  width = DEPTH['width']
  qkv = state['pretrained.blocks.2.attn.qkv.weight']
  for i, name in enumerate(('query', 'key', 'value')):  # the fused rows, split
    np.testing.assert_array_equal(depth[f'backbone/blocks_2/attn/{name}/kernel'],
                                  qkv[i * width:(i + 1) * width].T)
  _assert_identity_adapters(loaded['params']['depth'], functools.partial(
      _block_spec, config.model.depth.adapter, width, width), rng)


def _edited(files, tmp_path, name, edit):
  """A copy of file ``name`` with ``edit(state)`` applied, saved like the original."""
  state = common.read_state_dict(files[name])
  edit(state)
  path = tmp_path / files[name].name
  if path.suffix == '.safetensors':
    save_file(state, str(path))
  else:
    torch.save({k: torch.from_numpy(np.array(v)) for k, v in state.items()}, path)
  return {**files, name: path}


def _drop(key):
  return lambda state: state.pop(key)


def _reshape(key):
  def edit(state):
    state[key] = state[key][:-1]
  return edit


@pytest.mark.parametrize('network,name,edit,named', [
    ('depth', 'hf', _drop('head.conv2.bias'), r'missing keys \(1\): head\.conv2\.bias'),
    ('depth', 'hf', _reshape('backbone.encoder.layer.3.mlp.fc1.weight'),
     r'backbone\.encoder\.layer\.3\.mlp\.fc1\.weight -> backbone/blocks_3/mlp/fc1/kernel: '
     r'checkpoint \(64, 255\) vs model \(64, 256\)'),
    ('depth', 'original', _drop('pretrained.blocks.1.attn.qkv.bias'),
     r'missing keys \(\d\): pretrained\.blocks\.1\.attn\.qkv\.bias'),  # its q, k, v
    ('pose', 'pose', _drop('dec_blocks.1.cross_attn.projv.bias'),
     r'missing keys \(1\): dec_blocks_1/cross_attn/projv/bias'),
    ('pose', 'pose', _reshape('enc_blocks.0.mlp.fc2.weight'),
     r'shape mismatches \(1\): enc_blocks_0/mlp/fc2/kernel: checkpoint \(256, 63\) vs model '
     r'\(256, 64\)'),
    ('optical_flow', 'position_encoder', _drop('encoder.layer3.1.bn2.running_var'),
     r'missing keys \(1\): encoder/layer3_1/bn2/var'),
    ('appearance_flow', 'transform', _reshape('decoder.11.conv.weight'),
     r'shape mismatches \(1\): decoder/head_1/conv/kernel: checkpoint \(3, 3, 32, 2\) vs model '
     r'\(3, 3, 32, 3\)'),
])
def test_a_missing_or_misshaped_key_is_named(files, fresh, tmp_path, network, name, edit, named):
  broken = _edited(files, tmp_path, name, edit)
  config = _config(broken, networks=(network,), depth=name if network == 'depth' else 'hf')
  with pytest.raises(CheckpointError, match=named):
    pretrained.load_pretrained(fresh, config.model)
