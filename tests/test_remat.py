"""models/remat: the plain block's values, gradients and dropout masks, the forward pass's masks
in the recomputation, a recomputation XLA keeps, one that waits for the whole cotangent, and
runs of equal blocks as loops."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endofast3r_jax import adapters as A
from endofast3r_jax.models import croco, remat

GRID, WIDTH, HEADS = (4, 4), 16, 2


class _Encoder(nn.Module):
  """Three CroCo encoder blocks with DoMoRA on their qkv, as Reloc3r applies them."""
  rematerialise: bool
  adapter: A.AdapterSpec

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool) -> jnp.ndarray:
    rope = croco.rope_tables(croco.patch_positions(*GRID), WIDTH // HEADS)
    for i in range(3):
      block = croco.EncoderBlock(HEADS, 2.0, self.adapter, name=f'blocks_{i}')
      x = remat.call(block, x, rematerialise=self.rematerialise, rope=rope, train=train)
    return x


class _Mlps(nn.Module):
  """Two token-wise MLPs: nothing mixes the tokens."""
  rematerialise: bool

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    for i in range(2):
      x = remat.call(croco.Mlp(4 * WIDTH, name=f'mlp_{i}'), x, rematerialise=self.rematerialise)
    return x


def _adapter(dropout: float) -> A.AdapterSpec:
  return A.AdapterSpec('domora', 4, 8, mora_dropout=dropout, gradient_fence=True)


def _tokens(seed: int = 0) -> jnp.ndarray:
  return jax.random.normal(jax.random.PRNGKey(seed), (2, GRID[0] * GRID[1], WIDTH))


def _trained(params, seed: int = 3):
  """Every leaf moved off its init (the adapters' zeros too): every path carries a gradient."""
  leaves, treedef = jax.tree.flatten(params)
  keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
  return jax.tree.unflatten(treedef, [v + 0.05 * jax.random.normal(k, v.shape)
                                      for v, k in zip(leaves, keys)])


def _in_adapter(path) -> bool:
  return 'adapter' in [key.key for key in path]


def _frozen_but_adapters(params):
  """stop_gradient on every leaf outside the adapters, as training/step.py freezes them."""
  return jax.tree_util.tree_map_with_path(
      lambda path, p: p if _in_adapter(path) else jax.lax.stop_gradient(p), params)


@pytest.mark.parametrize('freeze', (False, True))
def test_same_parameters_values_and_gradients_as_the_plain_blocks(freeze):
  """With ``freeze``, the backward differentiates the adapters alone (symbolic zeros). Both
  draw MoRA's dropout masks (rate 0.5) from the same key per block."""
  x = _tokens()
  plain, rematerialised = (_Encoder(flag, _adapter(0.5)) for flag in (False, True))
  params = plain.init(jax.random.PRNGKey(1), x, True)['params']
  shapes = jax.eval_shape(lambda k: rematerialised.init(k, x, True),
                          jax.random.PRNGKey(1))['params']
  assert jax.tree.structure(shapes) == jax.tree.structure(params)
  params = _trained(params)
  weights = jax.random.normal(jax.random.PRNGKey(2), x.shape)

  def value_and_grads(model):
    frozen = _frozen_but_adapters if freeze else lambda p: p
    loss = lambda p, x: jnp.sum(weights * model.apply({'params': frozen(p)}, x, True,
                                                      rngs={'dropout': jax.random.PRNGKey(7)}))
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, x)

  (v0, (gp0, gx0)), (v1, (gp1, gx1)) = value_and_grads(plain), value_and_grads(rematerialised)
  np.testing.assert_allclose(v1, v0, rtol=1e-6)
  # Float32 rounding of differently fused programs: within a few ulps of each array's largest.
  close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6 * np.abs(b).max())
  close(gx1, gx0)
  for a, b in zip(jax.tree.leaves(gp1), jax.tree.leaves(gp0)):
    close(a, b)
  adapter_leaves = sum(_in_adapter(path) for path, _ in jax.tree_util.tree_leaves_with_path(gp1))
  nonzero = sum(bool(np.any(g != 0)) for g in jax.tree.leaves(gp1))
  assert nonzero == (adapter_leaves if freeze else len(jax.tree.leaves(gp1)))


def _exactly_differentiated(path) -> bool:
  """Leaves whose gradient is the loss's derivative: DoRA's detached norm (the reference's
  choice, docs/adapters.md) leaves the qkv kernel's and lora_a/lora_b's short of it."""
  names = [p.key for p in path]
  return not ({'lora_a', 'lora_b'} & set(names) or names[-2:] == ['qkv', 'kernel'])


def test_the_recomputation_uses_the_forward_pass_dropout_masks():
  """With MoRA dropout at 0.5, a gradient from masks other than the forward pass's would miss
  the finite difference of the loss by far more than its O(eps^2) error."""
  x = _tokens()
  model = _Encoder(True, _adapter(0.5))
  params = _trained(model.init(jax.random.PRNGKey(1), x, True)['params'])
  weights = jax.random.normal(jax.random.PRNGKey(2), x.shape)
  loss = jax.jit(lambda p, key: jnp.sum(
      weights * model.apply({'params': p}, x, True, rngs={'dropout': key})))
  key = jax.random.PRNGKey(7)
  assert abs(float(loss(params, key)) - float(loss(params, jax.random.PRNGKey(8)))) > 1e-3

  grads = jax.jit(jax.grad(loss))(params, key)
  direction = jax.tree_util.tree_map_with_path(
      lambda path, d: d if _exactly_differentiated(path) else jnp.zeros_like(d),
      _trained(jax.tree.map(jnp.zeros_like, params), seed=4))
  eps = 1e-2
  shifted = lambda s: jax.tree.map(lambda p, d: p + s * eps * d, params, direction)
  finite_difference = (float(loss(shifted(1.0), key)) - float(loss(shifted(-1.0), key))) / (2 * eps)
  directional = sum(float(jnp.vdot(g, d)) for g, d in
                    zip(jax.tree.leaves(grads), jax.tree.leaves(direction)))
  np.testing.assert_allclose(directional, finite_difference, rtol=1e-3)


def _input_cotangent(model: _Mlps, params, x: jnp.ndarray, cotangent: jnp.ndarray):
  _, vjp = jax.vjp(lambda x: model.apply({'params': params}, x), x)
  return jax.jit(vjp)(cotangent)[0]


def test_the_recomputation_waits_for_the_whole_output_cotangent():
  """A NaN in one token's output cotangent reaches every token's input cotangent only through
  the 0 · Σ cotangent that the recomputation's inputs carry: the MLPs never mix tokens."""
  x = _tokens()
  params = _Mlps(False).init(jax.random.PRNGKey(1), x)['params']
  cotangent = jnp.ones_like(x).at[0, 0, 0].set(jnp.nan)
  plain = _input_cotangent(_Mlps(False), params, x, cotangent)
  rematerialised = _input_cotangent(_Mlps(True), params, x, cotangent)
  assert np.isnan(plain[0, 0]).all() and np.isfinite(plain[:, 1:]).all()
  assert np.isnan(rematerialised).all()
  finite = _input_cotangent(_Mlps(True), params, x, jnp.ones_like(x))
  np.testing.assert_allclose(finite, _input_cotangent(_Mlps(False), params, x, jnp.ones_like(x)),
                             rtol=1e-6)


class _JaxRematMlps(nn.Module):
  """_Mlps through flax's nn.remat (jax.checkpoint), the reference recomputation."""

  @nn.compact
  def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
    for i in range(2):
      x = nn.remat(croco.Mlp)(4 * WIDTH, name=f'mlp_{i}')(x)
    return x


def test_xla_keeps_the_recomputation():
  """The compiled gradient recomputes at least what jax.checkpoint's does: XLA has merged
  neither recomputation into the forward pass."""
  x = _tokens()
  params = _Mlps(False).init(jax.random.PRNGKey(1), x)['params']
  flops = lambda model: float(jax.jit(jax.grad(
      lambda p: jnp.sum(model.apply({'params': p}, x) ** 2))).lower(params).compile()
                              .cost_analysis()['flops'])
  plain, reference, ours = flops(_Mlps(False)), flops(_JaxRematMlps()), flops(_Mlps(True))
  assert plain < reference <= ours, (plain, reference, ours)


# Ranks 4, 4, 4, 2, 2, 4: runs of three and two equal blocks, then one alone.
_STACK_RANKS = (4, 4, 4, 2, 2, 4)


class _Stack(nn.Module):
  """Six DoMoRA encoder blocks through ``call_sequence``, or through ``call`` one block at a
  time (``loop=None``), rematerialised or plain."""
  loop: bool | None
  dropout: float = 0.5
  rematerialise: bool = True

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool) -> jnp.ndarray:
    rope = croco.rope_tables(croco.patch_positions(*GRID), WIDTH // HEADS)
    spec = lambda r: A.AdapterSpec('domora', r, 2 * r, mora_dropout=self.dropout)
    blocks = [croco.EncoderBlock(HEADS, 2.0, spec(r), name=f'blocks_{i}')
              for i, r in enumerate(_STACK_RANKS)]
    if self.loop is None:
      for block in blocks:
        x = remat.call(block, x, rematerialise=self.rematerialise, rope=rope, train=train)
      return x
    return remat.call_sequence(blocks, x, rematerialise=self.rematerialise, loop=self.loop,
                               rope=rope, train=train)


def _stack_loss(loop: bool | None, dropout: float = 0.5, rematerialise: bool = True):
  x = _tokens()
  weights = jax.random.normal(jax.random.PRNGKey(2), x.shape)
  model = _Stack(loop, dropout, rematerialise)
  return lambda p, x, key: jnp.sum(weights * model.apply(
      {'params': _frozen_but_adapters(p)}, x, True, rngs={'dropout': key}))


def _compiled_stack_grad(params, x, loop: bool | None, rematerialise: bool):
  """The compiled parameter gradient of the stack's loss without dropout."""
  grad = jax.jit(jax.grad(_stack_loss(loop, 0.0, rematerialise)))
  return grad.lower(params, x, jax.random.PRNGKey(7)).compile()


@pytest.mark.parametrize('rematerialise', (True, False))
def test_runs_of_equal_blocks_as_loops_equal_the_blocks_one_by_one(rematerialise):
  """Same parameter tree, values and gradients (adapters and input) as the rematerialised
  blocks one by one, with the same dropout masks, looped or unrolled (and plain, block by
  block): a mask drawn otherwise at rate 0.5 would change the loss far beyond rounding."""
  x = _tokens()
  params = _trained(_Stack(None).init(jax.random.PRNGKey(1), x, True)['params'])
  for loop in (True, False):
    shapes = jax.eval_shape(lambda k, loop=loop: _Stack(loop, rematerialise=rematerialise)
                            .init(k, x, True), jax.random.PRNGKey(1))['params']
    assert jax.tree.structure(shapes) == jax.tree.structure(params)
  key = jax.random.PRNGKey(7)
  value_and_grad = lambda loop, flag: jax.jit(jax.value_and_grad(
      _stack_loss(loop, rematerialise=flag), argnums=(0, 1)))(params, x, key)
  v0, (gp0, gx0) = value_and_grad(None, True)
  other_masks = float(jax.jit(_stack_loss(None))(params, x, jax.random.PRNGKey(8)))
  assert abs(other_masks - float(v0)) > 1e-2 * abs(float(v0))
  close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6 * np.abs(b).max())
  for loop in (True, False) if rematerialise else (True, False, None):
    v, (gp, gx) = value_and_grad(loop, rematerialise)
    np.testing.assert_allclose(v, v0, rtol=1e-6)
    close(gx, gx0)
    assert jax.tree.structure(gp) == jax.tree.structure(gp0)
    for a, b in zip(jax.tree.leaves(gp), jax.tree.leaves(gp0)):
      close(a, b)
  adapter_grads = [g for path, g in jax.tree_util.tree_leaves_with_path(gp0) if _in_adapter(path)]
  assert all(np.any(g != 0) for g in adapter_grads)


@pytest.mark.parametrize('rematerialise', (True, False))
def test_a_loop_holds_one_copy_of_its_blocks(rematerialise):
  """The compiled gradient of the looped stack has one while loop per run of equal blocks,
  forward and backward, and fewer dot products than the unrolled one; unrolled, it has no
  loop and XLA counts the FLOPs of every block (plain, with the elementwise work that its
  backward recomputes). (No dropout: on CPU each mask's threefry is a loop of its own.)"""
  x = _tokens()
  params = _Stack(None, 0.0).init(jax.random.PRNGKey(1), x, True)['params']

  looped, unrolled, one_by_one = (_compiled_stack_grad(params, x, loop, rematerialise)
                                  for loop in (True, False, None))
  count = lambda c, op: sum(f' {op}(' in line for line in c.as_text().splitlines())
  assert count(looped, 'while') == 2 * 2  # runs of 3 and 2 blocks, forward and backward
  assert count(unrolled, 'while') == count(one_by_one, 'while') == 0
  assert count(looped, 'dot') < count(unrolled, 'dot')
  flops = lambda c: float(c.cost_analysis()['flops'])
  if rematerialise:
    np.testing.assert_allclose(flops(unrolled), flops(one_by_one), rtol=1e-3)
  else:  # the elementwise work that the saved dots leave to the backward: 3 % here
    assert flops(one_by_one) < flops(unrolled) < 1.05 * flops(one_by_one)
  assert flops(looped) < 0.8 * flops(unrolled)


def test_a_plain_loop_keeps_only_its_matmul_outputs():
  """A plain loop's residuals are stacked loop outputs, which XLA cannot fuse away: saving the
  dot outputs alone, it needs less memory for the backward than the plain blocks one by one."""
  x = _tokens()
  params = _Stack(None, 0.0).init(jax.random.PRNGKey(1), x, True)['params']

  def temporaries(loop: bool | None) -> int:
    compiled = _compiled_stack_grad(params, x, loop, rematerialise=False)
    return compiled.memory_analysis().temp_size_in_bytes

  assert temporaries(True) < temporaries(None)
