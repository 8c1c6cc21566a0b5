"""The two optimizers of the reference trainer and their StepLR schedule, in optax.

Endo-FASt3r (docs/training.md) trains with two Adams on every batch:

- phase ``flow`` (the reference's optimizer_0): the optical-flow ("position") networks;
- phase ``main`` (optimizer_1): the depth, pose and appearance-flow ("transform") trainables.

Both use lr 1e-4, torch ``StepLR(step_size=10 epochs, gamma=0.1)`` stepped once per epoch and
``clip_grad_norm_(1.0)``. Only the trainable partition (regexes of ``config.trainable``) moves.

The learning rate is an injected hyperparameter (``optax.inject_hyperparams``) that the train
step sets from the *global* step before each update, instead of a schedule inside the chain:
optax's schedule counter only advances on applied updates, so after a skipped non-finite update
it would drift from the epoch-based StepLR, which depends on the step alone.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax

from endofast3r_jax.training import partition

# The networks that each phase trains (docs/training.md), in their order in the patterns.
PHASE_NETWORKS = {'flow': ('optical_flow',), 'main': ('depth', 'pose', 'appearance_flow')}
PHASES = tuple(PHASE_NETWORKS)


def phase_patterns(config: ml_collections.ConfigDict) -> dict[str, tuple[str, ...]]:
  """The trainable-parameter regexes of each phase, from ``config.trainable``."""
  return {phase: tuple(p for network in networks for p in config.trainable[network])
          for phase, networks in PHASE_NETWORKS.items()}


def step_lr_schedule(learning_rate: float, lr_step_epochs: int, lr_gamma: float,
                     steps_per_epoch: int) -> optax.Schedule:
  """torch StepLR stepped per epoch, as a function of the optimisation step.

  lr(step) = learning_rate * lr_gamma ** floor(step / (lr_step_epochs * steps_per_epoch)).
  """
  if steps_per_epoch <= 0 or lr_step_epochs <= 0:
    raise ValueError(f'steps_per_epoch ({steps_per_epoch}) and lr_step_epochs '
                     f'({lr_step_epochs}) must be positive')
  return optax.exponential_decay(
      init_value=learning_rate, transition_steps=lr_step_epochs * steps_per_epoch,
      decay_rate=lr_gamma, staircase=True)


def jitted_update(loss_fn: Callable[..., jax.Array],
                  tx: optax.GradientTransformation) -> Callable[..., tuple]:
  """``step(params, opt_state, *data) -> (params, opt_state, loss)``: one jitted update of
  ``tx`` on ``loss_fn(params, *data)``, for the small fits outside the train step (the mini
  foundation pretraining, the Reloc3rX head calibration)."""
  @jax.jit
  def step(params, opt_state, *data):
    loss, grads = jax.value_and_grad(loss_fn)(params, *data)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  return step


def schedule_from_config(optim_cfg: ml_collections.ConfigDict,
                         steps_per_epoch: int) -> optax.Schedule:
  return step_lr_schedule(optim_cfg.learning_rate, optim_cfg.lr_step_epochs, optim_cfg.lr_gamma,
                          steps_per_epoch)


def phase_holds(config: ml_collections.ConfigDict) -> dict[str, tuple[tuple[tuple[str, ...], int], ...]]:
  """Per phase, ``(trainable regexes of a network, its optim.hold_steps)`` for every network
  that ``config.optim.hold_steps`` holds (> 0)."""
  for network, steps in config.optim.hold_steps.items():
    if steps < 0:
      raise ValueError(f'optim.hold_steps.{network} must be >= 0, got {steps}')
  return {phase: tuple((tuple(config.trainable[network]), int(config.optim.hold_steps[network]))
                       for network in networks if config.optim.hold_steps[network])
          for phase, networks in PHASE_NETWORKS.items()}


def _hold(inner_mask: Any, steps: int) -> optax.GradientTransformation:
  """A zero update on ``inner_mask``'s leaves for the first ``steps`` updates (Adam's moments
  still accumulate); ``inner_mask`` has the MaskedNode layout that optax.partition hands in."""
  return optax.masked(
      optax.scale_by_schedule(lambda count: (count >= steps).astype(jnp.float32)), inner_mask)


def flat(leaves: Sequence[jax.Array]) -> jax.Array:
  """``leaves`` as one float32 vector. A reduction over it (finiteness, a norm) is one XLA
  operation instead of one per leaf: docs/training.md, "Per-leaf work"."""
  if not leaves:
    return jnp.zeros((0,), jnp.float32)
  return jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in leaves])


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
  """``optax.clip_by_global_norm`` (the same state and scaling) with the norm of :func:`flat`."""

  def update(updates, state, params=None):
    del params
    norm = jnp.linalg.norm(flat(jax.tree.leaves(updates)))
    unclipped = norm < max_norm
    return jax.tree.map(
        lambda u: jax.lax.select(unclipped, u, (u / norm.astype(u.dtype)) * max_norm),
        updates), state

  return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def phase_optimizer(mask: Any, grad_clip_norm: float | None, learning_rate: float,
                    holds: tuple[tuple[Any, int], ...] = ()) -> optax.GradientTransformation:
  """One phase's clipped Adam on the leaves where ``mask`` (zero update, no state elsewhere).

  ``learning_rate``: the initial value; the step injects lr(step). The clip sees only the
  trainable leaves, as torch's ``clip_grad_norm_`` does; it scales by ``c / max(|g|, c)``, torch
  by ``c / (|g| + 1e-6)``: < 1e-6 relative apart, only on clipped steps. ``holds``:
  ``(mask, steps)`` pairs (``optim.hold_steps``) whose trainable leaves get a zero update for
  the phase's first ``steps`` optimizer updates.
  """
  clip = [clip_by_global_norm(grad_clip_norm)] if grad_clip_norm else []
  held = [_hold(jax.tree.map(lambda t, h: h if t else optax.MaskedNode(), mask, hold_mask),
                steps) for hold_mask, steps in holds]
  adam = optax.chain(
      *clip, optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-8),
      optax.inject_hyperparams(optax.scale_by_learning_rate)(learning_rate=learning_rate), *held)
  return partition.partition_optimizer(adam, mask)
