"""The two-phase step against torch: StepLR, Adam + clip_grad_norm_, freezing, NaN skipping."""

import jax
import jax.numpy as jnp
import numpy as np
import torch

from endofast3r_jax.training import optim
from endofast3r_jax.training import partition
from endofast3r_jax.training import state as state_lib
from endofast3r_jax.training import step as step_lib

X = np.array([[1.0, -2.0, 3.0], [0.5, 4.0, -1.0]], np.float32)
Y = np.array([[10.0, -3.0, 2.0], [1.0, 8.0, 0.0]], np.float32)
PATTERNS = {'flow': (r'optical_flow/.*',), 'main': (r'depth/head/.*',)}


def _params(rng):
  return {
      'optical_flow': {'w': rng.normal(size=(3,)).astype(np.float32)},
      'depth': {'backbone': {'w': rng.normal(size=(3,)).astype(np.float32)},
                'head': {'w': rng.normal(size=(3,)).astype(np.float32)}},
  }


def _flow_loss(params, batch_stats, batch, rng):
  del rng
  loss = jnp.sum((params['optical_flow']['w'] * batch['x'] - batch['y']) ** 2)
  return loss, {'metrics': {}, 'batch_stats': {'count': batch_stats['count'] + 1}, 'outputs': {}}


def _main_loss(params, batch_stats, batch, rng):
  del rng
  d = params['depth']
  pred = d['head']['w'] * d['backbone']['w'] * batch['x'] + params['optical_flow']['w']
  loss = jnp.sum((pred - batch['y']) ** 2)
  # The main phase must see the flow phase's new batch statistics.
  return loss, {'metrics': {'seen_count': batch_stats['count']}, 'batch_stats': batch_stats,
                'outputs': {}}


def _setup(params, lr=1e-1, steps_per_epoch=2, lr_step_epochs=1):
  masks = {name: partition.trainable_mask(params, PATTERNS[name]) for name in PATTERNS}
  phases = tuple(
      step_lib.Phase(name, fn, masks[name], optim.phase_optimizer(masks[name], 1.0, lr))
      for name, fn in (('flow', _flow_loss), ('main', _main_loss)))
  schedule = optim.step_lr_schedule(lr, lr_step_epochs, 0.1, steps_per_epoch)
  state = state_lib.create({'params': params, 'batch_stats': {'count': jnp.zeros(())}},
                           {p.name: p.tx for p in phases}, jax.random.PRNGKey(0))
  return jax.jit(step_lib.make_train_step(phases, schedule)), state


def test_step_lr_schedule_matches_torch():
  steps_per_epoch, epochs = 5, 7
  sched = optim.step_lr_schedule(1e-4, 3, 0.1, steps_per_epoch)
  opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-4)
  torch_sched = torch.optim.lr_scheduler.StepLR(opt, step_size=3, gamma=0.1)
  for epoch in range(epochs):
    for i in range(steps_per_epoch):
      np.testing.assert_allclose(float(sched(epoch * steps_per_epoch + i)),
                                 opt.param_groups[0]['lr'], rtol=1e-6)
    opt.step()
    torch_sched.step()


def test_two_phase_step_matches_torch_adam_with_clipping(rng):
  params = _params(rng)
  train_step, state = _setup(jax.tree.map(jnp.asarray, params))
  tp = jax.tree.map(lambda a: torch.nn.Parameter(torch.tensor(a)), params)
  opt_flow = torch.optim.Adam([tp['optical_flow']['w']], lr=1e-1)
  opt_main = torch.optim.Adam([tp['depth']['head']['w']], lr=1e-1)
  scheds = [torch.optim.lr_scheduler.StepLR(o, 1, 0.1) for o in (opt_flow, opt_main)]
  x, y = torch.tensor(X), torch.tensor(Y)
  backbone0 = params['depth']['backbone']['w'].copy()
  for step in range(5):
    state, metrics, _ = train_step(state, {'x': X, 'y': Y})
    opt_flow.zero_grad()
    lf = torch.sum((tp['optical_flow']['w'] * x - y) ** 2)
    lf.backward()
    flow_norm = torch.nn.utils.clip_grad_norm_([tp['optical_flow']['w']], 1.0)
    opt_flow.step()
    opt_main.zero_grad()
    d = tp['depth']
    lm = torch.sum((d['head']['w'] * d['backbone']['w'].detach() * x
                    + tp['optical_flow']['w'].detach() - y) ** 2)
    lm.backward()
    main_norm = torch.nn.utils.clip_grad_norm_([d['head']['w']], 1.0)
    opt_main.step()
    np.testing.assert_allclose(metrics['flow/loss'], lf.item(), rtol=1e-5)
    np.testing.assert_allclose(metrics['main/loss'], lm.item(), rtol=1e-5)
    np.testing.assert_allclose(metrics['flow/grad_norm'], flow_norm.item(), rtol=1e-5)
    np.testing.assert_allclose(metrics['main/grad_norm'], main_norm.item(), rtol=1e-5)
    assert float(metrics['main/seen_count']) == step + 1
    if step % 2 == 1:  # StepLR: one epoch = 2 steps
      for s in scheds:
        s.step()
  for path in (('optical_flow', 'w'), ('depth', 'head', 'w')):
    got, want = state.params, tp
    for k in path:
      got, want = got[k], want[k]
    np.testing.assert_allclose(got, want.detach().numpy(), rtol=2e-5, atol=1e-6)
  np.testing.assert_array_equal(state.params['depth']['backbone']['w'], backbone0)
  assert int(state.step) == 5 and int(state.total_skips) == 0


def test_clip_over_many_leaves_matches_torch_clip_grad_norm(rng):
  """One norm over the flat concatenation of every leaf (optim.flat), clipped or not."""
  grads = {'a': rng.normal(size=(3, 5)), 'b': {'c': rng.normal(size=(7,)),
                                               'd': rng.normal(size=(2, 2, 3))}}
  grads = jax.tree.map(lambda g: g.astype(np.float32), grads)
  for max_norm in (0.5, 100.0):
    clip = optim.clip_by_global_norm(max_norm)
    clipped, _ = clip.update(jax.tree.map(jnp.asarray, grads), clip.init(grads))
    tensors = [torch.nn.Parameter(torch.zeros(g.shape)) for g in jax.tree.leaves(grads)]
    for t, g in zip(tensors, jax.tree.leaves(grads)):
      t.grad = torch.tensor(g)
    norm = torch.nn.utils.clip_grad_norm_(tensors, max_norm)
    assert (norm.item() > max_norm) == (max_norm == 0.5)
    np.testing.assert_allclose(jnp.linalg.norm(optim.flat(jax.tree.leaves(grads))), norm.item(),
                               rtol=1e-6)
    for got, t in zip(jax.tree.leaves(clipped), tensors):
      np.testing.assert_allclose(got, t.grad.numpy(), rtol=1e-6)


def test_frozen_leaves_have_no_optimizer_state(rng):
  params = jax.tree.map(jnp.asarray, _params(rng))
  _, state = _setup(params)
  # Adam moments (mu, nu) exist for the one trainable leaf of each phase only.
  for name in ('flow', 'main'):
    sizes = [x.size for x in jax.tree.leaves(state.opt_state[name]) if x.ndim == 1]
    assert sizes == [3, 3], (name, sizes)


def test_non_finite_loss_skips_the_update(rng):
  params = jax.tree.map(jnp.asarray, _params(rng))
  train_step, state = _setup(params)
  state, _, _ = train_step(state, {'x': X, 'y': Y})
  before = jax.tree.map(np.asarray, state)
  bad = Y.copy()
  bad[0, 0] = np.nan
  for i in range(2):
    state, metrics, _ = train_step(state, {'x': X, 'y': bad})
    assert int(metrics['skipped']) == 1 and int(metrics['consecutive_skips']) == i + 1
  after = jax.tree.map(np.asarray, state)
  for a, b in zip(jax.tree.leaves(before.params), jax.tree.leaves(after.params)):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(jax.tree.leaves(before.opt_state), jax.tree.leaves(after.opt_state)):
    np.testing.assert_array_equal(a, b)
  assert int(state.step) == 3 and int(state.total_skips) == 2
  state, metrics, _ = train_step(state, {'x': X, 'y': Y})
  assert int(metrics['consecutive_skips']) == 0 and int(state.total_skips) == 2
  assert not np.array_equal(state.params['optical_flow']['w'], before.params['optical_flow']['w'])
