"""The benchmarks' shared timer: the sides of a comparison called in turn."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import statistics
import time


def alternating_ms(fns: Mapping[str, Callable[[], object]], repeats: int,
                   warmup: int = 1) -> dict[str, list[float]]:
  """Wall times in ms of each of ``fns``, called in turn (a, b, a, b, ...) for ``repeats``
  rounds after ``warmup`` untimed rounds. Each ``fn`` must block until its result is ready.

  On a shared machine a slow spell lasts seconds: timed back to back, it lands on one side and
  flips a ratio. Taken in turn, both sides see it (docs/training.md, "Timing JAX against torch
  on a shared machine")."""
  for _ in range(warmup):
    for fn in fns.values():
      fn()
  times = {name: [] for name in fns}
  for _ in range(repeats):
    for name, fn in fns.items():
      start = time.perf_counter()
      fn()
      times[name].append(1e3 * (time.perf_counter() - start))
  return times


def medians(times: Mapping[str, Sequence[float]]) -> dict[str, float]:
  """Each side's median of :func:`alternating_ms`'s times."""
  return {name: statistics.median(side) for name, side in times.items()}


def median_ratio(numerator: Sequence[float], denominator: Sequence[float]) -> float:
  """The median over rounds of ``numerator[i] / denominator[i]``: the ratio of two timings
  taken in the same rounds (:func:`alternating_ms`)."""
  if len(numerator) != len(denominator) or not numerator:
    raise ValueError(f'need two equally long, non-empty timings, got {len(numerator)} and '
                     f'{len(denominator)}')
  return statistics.median(a / b for a, b in zip(numerator, denominator))
