"""The benchmarks' shared timer."""

from __future__ import annotations

from collections.abc import Callable
import statistics
import time


def median_ms(fn: Callable[[], object], repeats: int) -> float:
  """Median wall time of ``fn()`` in ms over ``repeats`` calls, after one untimed warm-up call.
  ``fn`` must block until its result is ready (``block_until_ready`` for JAX)."""
  fn()
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return 1e3 * statistics.median(times)
