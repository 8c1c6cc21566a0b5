"""Shared test set-up: float32 matmuls at full precision everywhere (TF32 on GPUs would change
what the 1e-4 / 1e-5 tolerances mean), XLA's quick compile (the suite's time is mostly
compilation; the subprocess runs below have always used it), a deterministic numpy RNG per
test, and the environment of the training subprocesses."""

import glob
import mmap
import os

os.environ.setdefault('XLA_PYTHON_CLIENT_PREALLOCATE', 'false')

import jax
import jaxlib
import numpy as np
import pytest

from endofast3r_jax import xla_cpu


def _jaxlib_knows(flag: str) -> bool:
  """Whether this jaxlib registers the XLA flag ``--name=value`` (XLA aborts on an unknown one)."""
  name = flag.lstrip('-').split('=', 1)[0].encode()
  for path in glob.glob(os.path.join(os.path.dirname(jaxlib.__file__), '*.so')):
    with open(path, 'rb') as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
      if m.find(name) >= 0:
        return True
  return False


# With the backend passes off (below), XLA:CPU's elemental emitters compile the suite's
# programs 2-3x faster than its fusion emitters (docs/training.md, "Compile time of the test
# suite"); with the passes on they are slower, so the entry points keep jaxlib's default.
ELEMENTAL_EMITTERS = '--xla_cpu_use_fusion_emitters=false'
QUICK_COMPILE_XLA_FLAGS = ELEMENTAL_EMITTERS if _jaxlib_knows(ELEMENTAL_EMITTERS) else ''
if QUICK_COMPILE_XLA_FLAGS:
  xla_cpu.add_flag(QUICK_COMPILE_XLA_FLAGS)

jax.config.update('jax_default_matmul_precision', 'highest')
# The default suite's programs compile with fewer of XLA's and LLVM's backend passes
# (tests/test_objective.py: 114 s instead of 157 s). What the tests check (values, gradients,
# bitwise resume) does not depend on those passes; benchmarks/ time the optimised programs.
jax.config.update('jax_disable_most_optimizations', True)


# The files that take longest (seconds of one worker, measured at 270fe95), in that order, start
# first; the rest follow in name order. `make test` keeps this order (--no-loadscope-reorder,
# pytest-xdist 3.8): xdist's own order, most tests first, left the real task's fixture to the
# end, run by one worker while the other had nothing left (docs/training.md, "Compile time of
# the test suite").
LONGEST_FIRST = (
    'test_task_real.py',  # 266 s
    'test_objective.py',  # 217 s
    'test_calibrate_head.py',  # 94 s
    'test_data_synthetic.py',  # 93 s
    'test_predict.py',  # 82 s
    'test_foundation.py',  # 82 s
    'test_benchmarks.py',  # 78 s
    'test_pose_parity.py',  # 72 s
    'test_training_loop.py',  # 55 s
    'test_cli.py',  # 47 s
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
  rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(LONGEST_FIRST)))


@pytest.fixture(autouse=True)
def optimised_compile_for_slow_tests(request):
  """The ``slow`` tests run real-size programs, whose run time the backend passes decide."""
  if request.node.get_closest_marker('slow') is None:
    yield
    return
  jax.config.update('jax_disable_most_optimizations', False)
  yield
  jax.config.update('jax_disable_most_optimizations', True)


@pytest.fixture
def rng() -> np.random.Generator:
  return np.random.default_rng(0)


@pytest.fixture(scope='module')
def subprocess_env(tmp_path_factory) -> dict[str, str]:
  """The environment of a test's training subprocesses: CPU, the default device count, the
  suite's quick compile, and a persistent compilation cache of the module's own (so its later
  runs do not compile again)."""
  e = dict(os.environ)
  e.update(JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp('jax_cache')),
           JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS='0',
           JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES='0',
           JAX_DISABLE_MOST_OPTIMIZATIONS='1', JAX_PLATFORMS='cpu')
  e['XLA_FLAGS'] = QUICK_COMPILE_XLA_FLAGS
  return e
