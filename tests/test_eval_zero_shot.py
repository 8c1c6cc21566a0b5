"""Zero-shot predictors at the sizes of a config (configs/demo.py's reduced networks), from
files in the official namings: a transformers Depth Anything V2 saved by ``save_pretrained``
(HF hub safetensors) and a torch Reloc3r state dict written with ``safetensors.numpy``; and
``eval.py`` scoring a run and both zero-shot models in one invocation."""

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file
from safetensors.numpy import save_file

torch = pytest.importorskip('torch')
transformers = pytest.importorskip('transformers')

from configs import demo  # noqa: E402
from endofast3r_jax.evaluation import predictors  # noqa: E402
from endofast3r_jax.evaluation import protocols  # noqa: E402
from endofast3r_jax.models.depth_anything import preprocess_for_depth_anything  # noqa: E402
from endofast3r_jax.models.reloc3r import preprocess_reloc3r_image  # noqa: E402
from tests.pose_torch_reference import TorchReloc3r, randomize_  # noqa: E402
from tests.test_predict import demo_run  # noqa: E402,F401  (the tiny demo run fixture)

REPO = pathlib.Path(__file__).resolve().parents[1]
FRAME_HW = (32, 40)


def _config():
  config = demo.get_config()
  config.data.height, config.data.width = FRAME_HW
  config.eval.zero_shot_depth_input_size = 42  # 32x40 frames -> 42x56 (3x4 patches)
  config.eval.zero_shot_pose_width = 48  # -> 38x48, cropped to 32x48 (2x3 patches)
  return config


def _frames(rng, n):
  return rng.uniform(0.0, 1.0, (n, *FRAME_HW, 3)).astype(np.float32)


@pytest.fixture(scope='module')
def dav2_file(tmp_path_factory):
  """(transformers model, its model.safetensors) at configs/demo.py's depth sizes."""
  depth = demo.get_config().model.depth
  torch.manual_seed(0)
  backbone = transformers.Dinov2Config(
      hidden_size=depth.width, num_hidden_layers=depth.depth, num_attention_heads=depth.num_heads,
      patch_size=14, image_size=518, out_indices=[i + 1 for i in depth.out_indices],
      apply_layernorm=True, reshape_hidden_states=False)
  hf_config = transformers.DepthAnythingConfig(
      backbone_config=backbone, reassemble_hidden_size=depth.width,
      neck_hidden_sizes=list(depth.out_channels), fusion_hidden_size=depth.features,
      head_hidden_size=32, reassemble_factors=[4, 2, 1, 0.5], depth_estimation_type='relative',
      max_depth=1)
  model = transformers.DepthAnythingForDepthEstimation(hf_config).eval()
  with torch.no_grad():
    for p in model.parameters():
      p.add_(0.05 * torch.randn_like(p))
    model.head.conv3.bias.fill_(0.5)  # a positive disparity through the final ReLU
  folder = tmp_path_factory.mktemp('dav2')
  model.save_pretrained(folder)
  path = folder / 'model.safetensors'
  assert 'backbone.encoder.layer.0.attention.attention.query.weight' in load_file(str(path))
  return model, path


@pytest.fixture(scope='module')
def reloc3r_file(tmp_path_factory):
  """(torch Reloc3r, its safetensors state dict) at configs/demo.py's pose sizes."""
  pose = demo.get_config().model.pose
  model = TorchReloc3r('reloc3r', enc_width=pose.enc_width, enc_depth=pose.enc_depth,
                       enc_heads=pose.enc_heads, dec_width=pose.dec_width,
                       dec_depth=pose.dec_depth, dec_heads=pose.dec_heads,
                       head_width=pose.head_width).eval()
  path = tmp_path_factory.mktemp('reloc3r') / 'model.safetensors'
  save_file(randomize_(model, seed=5), str(path))
  return model, path


def test_zero_shot_dav2_at_the_config_sizes(dav2_file, rng):
  model, path = dav2_file
  frames = _frames(rng, 3)
  x = np.concatenate([preprocess_for_depth_anything(f, 42) for f in frames])
  assert x.shape == (3, 42, 56, 3)
  with torch.no_grad():
    ref = model(pixel_values=torch.from_numpy(x).permute(0, 3, 1, 2)).predicted_depth.numpy()

  predictor = predictors.zero_shot_dav2(str(path), _config())
  out = predictor.depth(frames)
  assert predictor.pose is None and out.shape == ref.shape == (3, 42, 56)
  np.testing.assert_allclose(out, np.maximum(ref, 1e-8), atol=1e-4 * np.abs(ref).max())


def test_zero_shot_reloc3r_at_the_config_sizes(reloc3r_file, rng):
  model, path = reloc3r_file
  frame_a, frame_b = _frames(rng, 2), _frames(rng, 2)

  def views(frames):
    return torch.from_numpy(np.stack([preprocess_reloc3r_image(f, 48) for f in frames])
                            ).permute(0, 3, 1, 2)

  assert views(frame_a).shape == (2, 3, 32, 48)
  with torch.no_grad():
    ref = model(views(frame_a), views(frame_b))[2].numpy()

  predictor = predictors.zero_shot_reloc3r(str(path), _config())
  out = predictor.pose(frame_a, frame_b)
  assert predictor.depth is None and out.shape == (2, 4, 4)
  np.testing.assert_allclose(out, ref, atol=2e-5 * max(1.0, np.abs(ref).max()))


@pytest.mark.slow  # about a minute of CPU: a run and two foundation models compiled twice
def test_eval_scores_a_run_and_both_zero_shot_models_in_one_table(demo_run, dav2_file,
                                                                  reloc3r_file, tmp_path):
  config, work, data = demo_run
  sizes = ['--config.eval.zero_shot_depth_input_size=126', '--config.eval.zero_shot_pose_width=160']
  out = subprocess.run(
      [sys.executable, 'eval.py', '--config', 'configs/demo.py', '--checkpoint', str(work),
       f'--config.data.root={data}', f'--out={tmp_path}', '--config.eval.batch_size=4',
       '--config.eval.export_images=False', f'--dav2_checkpoint={dav2_file[1]}',
       f'--reloc3r_checkpoint={reloc3r_file[1]}', *sizes],
      capture_output=True, text=True, cwd=REPO, timeout=900)
  assert out.returncode == 0, out.stderr[-3000:]
  main = [l.split(' | ')[1] for l in out.stdout.splitlines() if l.startswith('| synthetic | ')]
  assert main[:2] == ['Zero-shot DA V2', 'Zero-shot Reloc3r']
  assert main[2].startswith('Endo-FASt3r (')
  assert main[3:] == ['baseline: constant depth', 'baseline: mean GT inverse depth (image-blind)',
                      'baseline: identity pose', 'baseline: constant forward motion',
                      # the image-dependence block
                      'Zero-shot DA V2', main[2], 'baseline: constant depth',
                      'baseline: mean GT inverse depth (image-blind)']
  results = json.loads((tmp_path / 'eval_results.json').read_text())
  assert set(results['depth']['synthetic']['baselines']) == {'constant', 'mean_gt_inverse_depth'}
  assert set(results['pose']['synthetic']['1']['baselines']) == {'identity', 'constant_forward'}
  zero_shot = results['zero_shot']
  assert set(zero_shot) == {'Zero-shot DA V2', 'Zero-shot Reloc3r'}
  assert 'baselines' not in zero_shot['Zero-shot DA V2']['depth']['synthetic']
  assert np.isfinite(zero_shot['Zero-shot Reloc3r']['pose']['synthetic']['1']['ate_mean'])
  # The DA V2 row is what its predictor scores in-process at the config's sizes.
  config.eval.zero_shot_depth_input_size = 126
  expected = protocols.scared_depth(predictors.zero_shot_dav2(str(dav2_file[1]), config), config,
                                    with_baselines=False, log=lambda _: None)
  got = zero_shot['Zero-shot DA V2']['depth']['synthetic']
  for key in ('abs_rel', 'rmse', 'a1', 'spread_ratio'):
    assert got[key] == pytest.approx(expected[key], rel=1e-5), key
