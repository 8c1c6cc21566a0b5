"""benchmarks/train_step_torch.py at its tiny sizes: both main-phase steps run, start from the
same loss on the same weights and inputs, and train the same partition."""

import math
import os

import pytest

torch = pytest.importorskip('torch')
pytest.importorskip('transformers')
pytest.importorskip('torchmetrics')


@pytest.fixture
def quick_settings(monkeypatch):
  """One torch thread for this test (XLA's quick compile is the suite's, tests/conftest.py);
  the torch threads and the XLA_FLAGS that importing benchmarks/train_step.py extends are
  restored afterwards."""
  monkeypatch.setenv('XLA_FLAGS', os.environ.get('XLA_FLAGS', ''))
  previous = torch.get_num_threads()
  yield
  torch.set_num_threads(previous)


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


def test_full_run_hours_are_the_configs_epochs_over_the_shipped_training_split(quick_settings):
  from benchmarks import train_step  # pylint: disable=g-import-not-at-top
  split = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       'endofast3r_jax', 'data', 'splits', 'endovis', 'train_files.txt')
  with open(split) as f:
    samples = sum(1 for line in f if line.strip())
  config = train_step.paper_config(4)
  steps = config.optim.epochs * (samples // 4)
  assert (config.optim.epochs, steps) == (10, 10 * 3837)  # the paper: 10 epochs at batch 4
  # At the step time of the paper's 20 hours on an A100, the whole run takes those 20 hours.
  assert train_step.full_run_hours(20 * 3600 / steps, config) == pytest.approx(20)
  assert train_step.full_run_hours(1.0, train_step.paper_config(8)) == pytest.approx(
      10 * (samples // 8) / 3600)


_LIBRARY_PROBE = r'''
import sys, jax, jax.numpy as jnp, numpy as np
rng = np.random.default_rng(0)
x, w = rng.standard_normal((64, 96), np.float32), rng.standard_normal((96, 48), np.float32)
img, k = rng.standard_normal((1, 32, 40, 32), np.float32), rng.standard_normal((3, 3, 32, 32), np.float32)
dot = jax.jit(lambda x, w: x @ w)
conv = jax.jit(lambda i, k: jax.lax.conv_general_dilated(
    i, k, (1, 1), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC')))
ref_conv = np.zeros((1, 32, 40, 32))
padded = np.pad(img, ((0, 0), (1, 1), (1, 1), (0, 0)))
for dy in range(3):
  for dx in range(3):
    ref_conv += padded[:, dy:dy + 32, dx:dx + 40] @ k[dy, dx]
np.testing.assert_allclose(dot(x, w), x.astype(np.float64) @ w, rtol=1e-4, atol=1e-4)
np.testing.assert_allclose(conv(img, k), ref_conv, rtol=1e-4, atol=1e-4)
library = lambda hlo: ('ynnpack' if 'ynn_fusion' in hlo else 'onednn' if 'onednn_fusion' in hlo
                       else 'eigen')
print('dot:' + library(dot.lower(x, w).compile().as_text()),
      'conv:' + library(conv.lower(img, k).compile().as_text()))
'''


@pytest.mark.parametrize('name', ['ynnpack', 'ynnpack-dot+eigen-conv', 'eigen',
                                  'onednn-dot+ynnpack-conv', 'onednn-dot+eigen-conv'])
def test_every_cpu_library_candidate_takes_effect_and_computes_right(name, subprocess_env):
  """Each of benchmarks/cpu_backends.py's XLA_FLAGS sets gives the numpy dot and convolution,
  through the libraries it names (so a renamed or ignored flag fails here)."""
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  from benchmarks import cpu_backends  # pylint: disable=g-import-not-at-top
  env = dict(subprocess_env, XLA_FLAGS=cpu_backends.CANDIDATES[name])
  for optimising_off in ('JAX_DISABLE_MOST_OPTIMIZATIONS', 'JAX_COMPILATION_CACHE_DIR'):
    env.pop(optimising_off)  # the library fusions are optimisation passes, and uncached
  done = subprocess.run([sys.executable, '-c', _LIBRARY_PROBE], env=env, capture_output=True,
                        text=True, check=False)
  assert done.returncode == 0, done.stderr[-2000:]
  dot, conv = name.split('-dot+') if '-dot+' in name else (name, name)
  assert done.stdout.split() == [f'dot:{dot}', f'conv:{conv.removesuffix("-conv")}'], done.stdout


def test_entry_points_run_convolutions_through_eigen_and_dots_through_ynnpack(subprocess_env):
  """cli.run (train.py, eval.py, predict) starts JAX with xla_cpu's default: the probe's
  convolution compiles to Eigen, its dot to YNNPACK; a user's own YNNPACK setting is kept."""
  import subprocess  # pylint: disable=g-import-not-at-top
  import sys  # pylint: disable=g-import-not-at-top
  env = dict(subprocess_env)
  for optimising_off in ('JAX_DISABLE_MOST_OPTIMIZATIONS', 'JAX_COMPILATION_CACHE_DIR'):
    env.pop(optimising_off)
  entry_point = ('from endofast3r_jax import cli\n'
                 'def main(argv):\n' + ''.join(f'  {line}\n' for line in _LIBRARY_PROBE.splitlines())
                 + 'cli.run(main)\n')
  run = lambda flags: subprocess.run(
      [sys.executable, '-c', entry_point], env=dict(env, XLA_FLAGS=flags), capture_output=True,
      text=True, check=False)
  done = run('')
  assert done.returncode == 0, done.stderr[-2000:]
  assert done.stdout.split() == ['dot:ynnpack', 'conv:eigen'], done.stdout
  done = run('--xla_cpu_experimental_ynn_fusion_type=individual_dot,individual_convolution')
  assert done.stdout.split() == ['dot:ynnpack', 'conv:ynnpack'], done.stderr[-2000:]


def test_apply_defaults_adds_the_convolution_flag_once():
  from endofast3r_jax import xla_cpu  # pylint: disable=g-import-not-at-top
  environ = {'XLA_FLAGS': '--xla_force_host_platform_device_count=2'}
  assert xla_cpu.apply_defaults(environ) == (
      '--xla_force_host_platform_device_count=2 '
      '--xla_cpu_experimental_ynn_fusion_type=-individual_convolution')
  assert xla_cpu.apply_defaults(environ) == environ['XLA_FLAGS']
  assert xla_cpu.apply_defaults({}) == '--xla_cpu_experimental_ynn_fusion_type=-individual_convolution'
  mine = {'XLA_FLAGS': '--xla_cpu_experimental_ynn_fusion_type='}
  assert xla_cpu.apply_defaults(mine) == '--xla_cpu_experimental_ynn_fusion_type=' == mine['XLA_FLAGS']


def test_alternating_timer_takes_the_sides_in_turn_and_ratios_by_round(monkeypatch):
  """Each round calls every side once, in order; the ratio is the median of the per-round
  ratios, which a slow spell on both sides of one round leaves alone."""
  from benchmarks import timing  # pylint: disable=g-import-not-at-top
  clock, calls = [0.0], []
  cost = {'jax': [1.0, 1.0, 9.0, 1.0, 1.0, 1.0], 'torch': [2.0, 2.0, 18.0, 2.0, 2.0, 2.0]}

  def side(name):
    def fn():
      calls.append(name)
      clock[0] += cost[name][len([c for c in calls if c == name]) - 1]
    return fn

  monkeypatch.setattr(timing.time, 'perf_counter', lambda: clock[0])
  times = timing.alternating_ms({'jax': side('jax'), 'torch': side('torch')}, 5, warmup=1)
  assert calls == ['jax', 'torch'] * 6
  assert times == {'jax': [1e3, 9e3, 1e3, 1e3, 1e3], 'torch': [2e3, 18e3, 2e3, 2e3, 2e3]}
  assert timing.medians(times) == {'jax': 1e3, 'torch': 2e3}
  assert timing.median_ratio(times['torch'], times['jax']) == 2.0
  assert timing.median_ratio([3.0, 1.0, 5.0], [1.0, 1.0, 1.0]) == 3.0
  with pytest.raises(ValueError, match='equally long'):
    timing.median_ratio([1.0], [1.0, 2.0])


def test_op_profile_sums_each_module_over_its_blocks():
  """benchmarks/op_profile.py traces a real run and files each op under its Flax module, the
  block index folded; control flow's spans, which hold their bodies' ops, are left out."""
  import flax.linen as nn  # pylint: disable=g-import-not-at-top
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top
  from benchmarks import op_profile  # pylint: disable=g-import-not-at-top

  class Net(nn.Module):
    @nn.compact
    def __call__(self, x):
      for i in range(3):
        x = nn.Dense(256, name=f'blocks_{i}')(x)
      return jax.lax.map(lambda row: row * 2.0, x)

  x = np.ones((512, 256), np.float32)
  variables = Net().init(jax.random.key(0), x)
  by_source = op_profile.profile(Net().apply, variables, [x], runs=2)
  assert by_source['Net/blocks_* :: dot_general'] > 0, dict(by_source)
  assert not [s for s in by_source if 'blocks_0' in s or s.endswith(':: while')], dict(by_source)


def test_malloc_library_reads_the_preloaded_caching_malloc_from_the_process_maps(tmp_path):
  from endofast3r_jax import xla_cpu  # pylint: disable=g-import-not-at-top
  glibc = '7f1c0000-7f1c2000 r-xp 00000000 08:01 12 /usr/lib/x86_64-linux-gnu/libc.so.6\n'
  maps = {
      'system': glibc + '7f1d0000-7f1d1000 rw-p 00000000 00:00 0 [heap]\n',
      'tcmalloc': glibc + '7f1e0000-7f1e4000 r-xp 0 08:01 13 '
                          '/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4.5.10\n',
      'jemalloc': '7f1f0000-7f1f4000 r-xp 0 08:01 14 /opt/lib/libjemalloc.so.2\n' + glibc,
  }
  for expected, text in maps.items():
    (tmp_path / expected).write_text(text)
    assert xla_cpu.malloc_library(str(tmp_path / expected)) == expected
  assert xla_cpu.malloc_library(str(tmp_path / 'absent')) == 'unknown'
  # This process: the suite runs with the system malloc unless one is preloaded into it.
  preloaded = os.environ.get('LD_PRELOAD', '')
  mine = next((n for n in xla_cpu.CACHING_MALLOCS if n in preloaded), 'system')
  assert xla_cpu.malloc_library() == mine


def test_the_loop_names_the_malloc_and_a_caching_one_to_preload(caplog):
  from endofast3r_jax.training import loop  # pylint: disable=g-import-not-at-top
  with caplog.at_level('INFO', logger=loop.log.name):
    loop._log_malloc('system')
    loop._log_malloc('tcmalloc')
  system, tcmalloc = (r.getMessage() for r in caplog.records)
  assert system.startswith('malloc: system; on CPU a preloaded caching malloc')
  assert 'LD_PRELOAD=libtcmalloc_minimal.so.4' in system
  assert tcmalloc == 'malloc: tcmalloc'
