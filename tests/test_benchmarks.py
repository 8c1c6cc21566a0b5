"""benchmarks/train_step_torch.py at its tiny sizes: both main-phase steps run, start from the
same loss on the same weights and inputs, and train the same partition."""

import math
import os

import jax
import pytest

torch = pytest.importorskip('torch')
pytest.importorskip('transformers')
pytest.importorskip('torchmetrics')


@pytest.fixture
def quick_settings(monkeypatch):
  """XLA's quick compile (the subprocess tests' JAX_DISABLE_MOST_OPTIMIZATIONS) and one torch
  thread for this test; the torch threads and the XLA_FLAGS that importing
  benchmarks/train_step.py extends are restored afterwards."""
  monkeypatch.setenv('XLA_FLAGS', os.environ.get('XLA_FLAGS', ''))
  previous = jax.config.read('jax_disable_most_optimizations'), torch.get_num_threads()
  jax.config.update('jax_disable_most_optimizations', True)
  yield
  jax.config.update('jax_disable_most_optimizations', previous[0])
  torch.set_num_threads(previous[1])


def test_torch_and_jax_main_phase_steps_agree(quick_settings):
  from benchmarks import train_step_torch  # pylint: disable=g-import-not-at-top
  result = train_step_torch.main(['--tiny', '--steps', '1', '--threads', '1'])
  for side in ('jax', 'torch'):
    assert 0 < result[f'{side}_step_s'] < math.inf, side
    assert math.isfinite(result[f'{side}_first_loss']), side
  # The same starting weights (converted by the released-weights importer) and inputs.
  assert result['jax_first_loss'] == pytest.approx(result['torch_first_loss'], rel=1e-4)
  # The parameters that get a gradient: adapters, DPT neck and head, Reloc3r's patch_embed,
  # dec_norm and head, the appearance-flow net.
  assert result['jax_trainable_params'] == result['torch_trainable_params'] > 0
  assert result['torch_over_jax'] == pytest.approx(
      result['torch_step_s'] / result['jax_step_s'], rel=0.01, abs=1e-3)
