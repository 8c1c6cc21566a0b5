"""PEFT adapters as drop-in replacements for a frozen ``nn.Dense``: LoRA, Vector-LoRA, DoRA, MoRA
and the paper's DoMoRA (Eq. 6 of the paper source, ``eq:DoMoRA``), plus rank vectors, merging
and checkpoint conversion.

Contract used by the backbones (dinov2, croco):

    AdaptedDense(features, adapter=AdapterSpec(...) or None, name='query')(x, train=False)

- Without an adapter it is exactly ``nn.Dense(features)`` with params ``kernel`` (in, out) and
  ``bias`` (out,), so checkpoint import is a rename.
- With an adapter the frozen ``kernel``/``bias`` keep those names and every adapter parameter
  lives in a sub-dict ``adapter/`` so that one regex (``.*/adapter/.*``) selects them all:

  ==========================  ==============  ========================  ======================
  leaf                        shape           init                      kinds
  ==========================  ==============  ========================  ======================
  ``adapter/lora_a``          (in, r)         U(+-1/sqrt(in))           lora, vector_lora,
                                                                        dora, domora
  ``adapter/lora_b``          (r, out)        zeros                     same
  ``adapter/magnitude_delta`` (out,)          zeros                     dora, domora
  ``adapter/bias_delta``      (out,)          zeros                     dora, domora
  ``adapter/mora_m``          (r_hat, r_hat)  zeros                     mora, domora
  ==========================  ==============  ========================  ======================

  ``lora_a``/``lora_b``/``mora_m`` are stored in Dense layout (inputs first): torch's
  ``lora_A`` (r, in), ``lora_B`` (out, r) and MoRA's ``lora_A.weight`` (r_hat, r_hat) transposed.

DoRA magnitude and bias as offsets. The reference trains m (init ||W0|| per output unit) and the
bias (init b0). Here m = stop_gradient(||W0||) + magnitude_delta and b = b0 + bias_delta with
both deltas zero-initialised. ``d loss / d delta`` equals ``d loss / d m`` and Adam's update
depends on the gradients only, so training the delta follows the reference's trajectory exactly.
What the offset buys: the frozen ``kernel``/``bias`` are filled from a checkpoint *after*
``init``, and whatever W0 is loaded, a fresh adapter gives W = W0 and b = b0 exactly, with no
re-initialisation pass to remember.

The MoRA branch f_decomp(M f_comp(x)) sees ``x`` through dropout (rate 0.01 in the reference,
``'dropout'`` RNG) when ``train`` is True; the DoRA/LoRA branch has no dropout.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from endofast3r_jax.weights.errors import CheckpointError

KINDS = ('none', 'lora', 'vector_lora', 'dora', 'mora', 'domora')
MORA_TYPES = (1, 6)
MORA_RANK_RULES = ('same', 'budget')
ADAPTER = 'adapter'

_LORA_KINDS = frozenset({'lora', 'vector_lora', 'dora', 'domora'})
_DORA_KINDS = frozenset({'dora', 'domora'})
_MORA_KINDS = frozenset({'mora', 'domora'})


@dataclasses.dataclass(frozen=True)
class AdapterSpec:
  """One adapted projection: its family and rank (hashable, so it can be a module field).

  ``rank`` is the LoRA/DoRA rank r; ``mora_rank`` the MoRA square size r_hat (0 when the kind
  has no MoRA branch). ``lora_alpha`` None means scale 1 (the reference), else alpha / r.
  """
  kind: str  # lora | vector_lora | dora | mora | domora
  rank: int
  mora_rank: int
  mora_type: int = 6
  mora_dropout: float = 0.01
  dora_detach_norm: bool = False
  lora_alpha: float | None = None
  gradient_fence: bool = False  # see gradient_fence(); precision.gradient_fence

  def __post_init__(self):
    if self.kind not in KINDS or self.kind == 'none':
      raise ValueError(f'AdapterSpec.kind {self.kind!r}: expected one of {KINDS[1:]} '
                       '(use adapter=None for an unadapted Dense)')
    if self.has_lora and self.rank <= 0:
      raise ValueError(f'AdapterSpec({self.kind}): rank must be positive, got {self.rank}')
    if self.has_mora:
      if self.mora_type not in MORA_TYPES:
        raise ValueError(f'AdapterSpec.mora_type {self.mora_type}: expected one of {MORA_TYPES}')
      if self.mora_rank <= 0:
        raise ValueError(f'AdapterSpec({self.kind}): mora_rank must be positive, '
                         f'got {self.mora_rank}')
      if self.mora_type == 6 and self.mora_rank % 2:
        raise ValueError(f'AdapterSpec: MoRA type 6 (RoPE) needs an even mora_rank, '
                         f'got {self.mora_rank}')
      if not 0.0 <= self.mora_dropout < 1.0:
        raise ValueError(f'AdapterSpec.mora_dropout {self.mora_dropout} not in [0, 1)')

  @property
  def has_lora(self) -> bool:
    return self.kind in _LORA_KINDS

  @property
  def has_dora(self) -> bool:
    return self.kind in _DORA_KINDS

  @property
  def has_mora(self) -> bool:
    return self.kind in _MORA_KINDS

  @property
  def lora_scale(self) -> float:
    return 1.0 if self.lora_alpha is None else self.lora_alpha / self.rank


# ----------------------------------------------------------------------------- rank rules


def mora_rank_for(rule: str, rank: int, in_features: int, out_features: int,
                  mora_type: int = 6) -> int:
  """MoRA's square size r_hat for a LoRA rank r.

  'same': r_hat = r (Endo-FASt3r's Vector_MoRA). 'budget': the MoRA paper's equal-parameter rule
  r_hat = int(sqrt((in + out) r) + 0.5), rounded down to even for type 6 (RoPE pairs halves);
  kongds/MoRA leaves type 1 unrounded.
  """
  if rule == 'same':
    return rank
  if rule == 'budget':
    r_hat = int(math.sqrt((in_features + out_features) * rank) + 0.5)
    return r_hat // 2 * 2 if mora_type == 6 else r_hat
  raise ValueError(f'mora_rank_rule {rule!r}: expected one of {MORA_RANK_RULES}')


def block_specs(in_features: int, out_features: int, *, kind: str, ranks: Sequence[int],
                mora_rank_rule: str, mora_type: int, mora_dropout: float, dora_detach_norm: bool,
                lora_alpha: float | None, num_blocks: int | None = None,
                gradient_fence: bool = False) -> tuple[AdapterSpec | None, ...]:
  """One AdapterSpec (or None) per block; the keywords are an ``adapter_config``'s fields
  (configs/default.py), e.g. ``block_specs(d_in, d_out, **config.model.depth.adapter)``.

  ``in_features``/``out_features`` are those of the adapted projection (the 'budget' rule needs
  them). With ``num_blocks`` the rank list must have exactly that many entries.
  ``gradient_fence`` (``config.precision.gradient_fence``) is set on every spec.
  """
  ranks = tuple(int(r) for r in ranks)
  if kind not in KINDS:
    raise ValueError(f'adapter kind {kind!r}: expected one of {KINDS}')
  if num_blocks is not None and len(ranks) != num_blocks:
    raise ValueError(f'adapter ranks {ranks} has {len(ranks)} entries for {num_blocks} blocks')
  if kind == 'none':
    return (None,) * len(ranks)
  return tuple(AdapterSpec(
      kind=kind, rank=rank, mora_type=int(mora_type), mora_dropout=float(mora_dropout),
      mora_rank=(mora_rank_for(mora_rank_rule, rank, in_features, out_features, int(mora_type))
                 if kind in _MORA_KINDS else 0),
      dora_detach_norm=bool(dora_detach_norm), lora_alpha=lora_alpha,
      gradient_fence=gradient_fence) for rank in ranks)


# ----------------------------------------------------------------------------- MoRA maps


def cyclic_extend(x: jnp.ndarray, length: int) -> jnp.ndarray:
  """x[..., k mod d] for k < length: truncation when length <= d, wrap-around tiling beyond.

  This is MoRA's input padding (x' = [x, x[..., :pad]]) and its output decompression
  (tile ceil(out / L) times, truncate to out) in one rule.
  """
  d = x.shape[-1]
  reps = -(-length // d)
  if reps > 1:
    x = jnp.concatenate([x] * reps, axis=-1)
  return x[..., :length]


def mora_rope_tables(num_chunks: int, r_hat: int) -> tuple[np.ndarray, np.ndarray]:
  """cos/sin [num_chunks, r_hat] of the type-6 rotation, in float32 like the reference.

  inv_freq_j = 1 / 10000^(2j / r_hat), angle of chunk t = t * inv_freq, duplicated over halves.
  """
  inv_freq = np.float32(1.0) / (np.float32(10000.0) ** (
      np.arange(0, r_hat, 2, dtype=np.float32) / np.float32(r_hat)))
  freqs = np.outer(np.arange(num_chunks, dtype=np.float32), inv_freq).astype(np.float32)
  emb = np.concatenate([freqs, freqs], axis=-1)
  return np.cos(emb), np.sin(emb)


def mora_compress(x: jnp.ndarray, r_hat: int, mora_type: int = 6) -> jnp.ndarray:
  """f_comp: [..., d_in] -> [..., n, r_hat] rotated chunks (type 6) or [..., r_hat] sums (type 1).

  Both wrap-pad x to n = ceil(d_in / r_hat) chunks. Type 6 rotates chunk t by RoPE angle t
  (c cos + rotate_half(c) sin, rotate_half(c) = [-c_hi, c_lo]); type 1 sums the chunks.
  """
  n = -(-x.shape[-1] // r_hat)
  chunks = cyclic_extend(x, n * r_hat).reshape(*x.shape[:-1], n, r_hat)
  if mora_type == 1:
    return chunks.sum(axis=-2)
  if mora_type != 6:
    raise ValueError(f'mora_type {mora_type}: expected one of {MORA_TYPES}')
  cos, sin = mora_rope_tables(n, r_hat)
  half = r_hat // 2
  rotated = jnp.concatenate([-chunks[..., half:], chunks[..., :half]], axis=-1)
  return chunks * cos.astype(x.dtype) + rotated * sin.astype(x.dtype)


def mora_decompress(y: jnp.ndarray, out_features: int, mora_type: int = 6) -> jnp.ndarray:
  """f_decomp: [..., n, r_hat] (type 6) or [..., r_hat] (type 1) -> [..., out_features].

  Flatten to L values, then truncate (L >= out) or tile and truncate (L < out).
  """
  if mora_type == 6:
    y = y.reshape(*y.shape[:-2], -1)
  return cyclic_extend(y, out_features)


def mora_delta(x: jnp.ndarray, mora_m: jnp.ndarray, out_features: int,
               mora_type: int = 6) -> jnp.ndarray:
  """The MoRA branch f_decomp(M f_comp(x)), M in Dense layout (inputs first): [..., out]."""
  comp = mora_compress(x, mora_m.shape[0], mora_type)
  return mora_decompress(comp @ mora_m.astype(comp.dtype), out_features, mora_type)


# ----------------------------------------------------------------------------- DoRA weight


def dora_weight(kernel: jnp.ndarray, lora_a: jnp.ndarray, lora_b: jnp.ndarray,
                magnitude_delta: jnp.ndarray, scale: float = 1.0,
                detach_norm: bool = False) -> jnp.ndarray:
  """Paper Eq. 4: W' = m (W0 + s A B) / ||W0 + s A B||, one norm per output unit (axis 0).

  m = stop_gradient(||W0||) + magnitude_delta (see the module docstring). ``detach_norm`` is the
  DoRA paper's trick (§4.3): no gradient through ||W0 + s A B||; the reference keeps it.
  """
  chex.assert_rank(kernel, 2)
  chex.assert_shape(magnitude_delta, (kernel.shape[1],))
  direction = kernel + scale * (lora_a @ lora_b)
  # One reduction for both norms, so that with B = 0 they are bitwise equal (W' = W0 exactly)
  # even where XLA would fuse two separate reductions differently.
  norm_w0, norm = jnp.linalg.norm(jnp.stack([jax.lax.stop_gradient(kernel), direction]), axis=1)
  magnitude = norm_w0 + magnitude_delta
  if detach_norm:
    norm = jax.lax.stop_gradient(norm)
  return direction * (magnitude / norm)


# ----------------------------------------------------------------------------- the fence


@jax.custom_vjp
def gradient_fence(x: jnp.ndarray, params: Any) -> tuple[jnp.ndarray, Any]:
  """Identity whose backward makes d(loss)/dx data-depend on the finished d(loss)/d(params).

  A layer's weight gradients (xᵀ·dy, the DoRA and MoRA chains) feed only the optimizer, so XLA's
  memory scheduler is free to run them last, after the whole backward pass, and on XLA:CPU it
  does: every block's activation-sized dy and x then stay alive together. Routing x's cotangent
  through the parameter gradients forces each block to finish them before the block below
  starts (the full train step with ``precision.remat``: 18.0 → 8.3 GiB of temporaries).
  ``optimization_barrier`` alone does not do this: XLA removes barriers before it schedules.
  """
  return x, params


def _gradient_fence_fwd(x, params):
  return (x, params), None


def _gradient_fence_bwd(_, cotangents):
  dx, dparams = cotangents
  # The barrier keeps XLA from fusing the sum below into the gradients' own reductions (it
  # would turn sum(Σ_tokens dy) into one reduction of dy and leave Σ_tokens dy for later);
  # 0 * total is not folded (NaN semantics), so the dependency reaches the scheduler.
  dparams = jax.lax.optimization_barrier(dparams)
  total = sum(jnp.sum(leaf) for leaf in jax.tree.leaves(dparams))
  return dx + (0.0 * total).astype(dx.dtype), dparams


gradient_fence.defvjp(_gradient_fence_fwd, _gradient_fence_bwd)


# ----------------------------------------------------------------------------- the layer


class _AdapterParams(nn.Module):
  """Declares the adapter leaves of one projection (the ``adapter/`` sub-dict)."""
  spec: AdapterSpec
  in_features: int
  out_features: int

  @nn.compact
  def __call__(self) -> dict[str, jnp.ndarray]:
    spec, d_in, d_out = self.spec, self.in_features, self.out_features
    leaves = {}
    if spec.has_lora:
      # torch kaiming_uniform_(a=sqrt(5)) on lora_A (r, in): U(-1/sqrt(in), 1/sqrt(in)).
      leaves['lora_a'] = self.param(
          'lora_a', nn.initializers.variance_scaling(1 / 3, 'fan_in', 'uniform'), (d_in, spec.rank))
      leaves['lora_b'] = self.param('lora_b', nn.initializers.zeros, (spec.rank, d_out))
    if spec.has_dora:
      leaves['magnitude_delta'] = self.param('magnitude_delta', nn.initializers.zeros, (d_out,))
      leaves['bias_delta'] = self.param('bias_delta', nn.initializers.zeros, (d_out,))
    if spec.has_mora:
      leaves['mora_m'] = self.param(
          'mora_m', nn.initializers.zeros, (spec.mora_rank, spec.mora_rank))
    return leaves


class AdaptedDense(nn.Module):
  """A frozen Dense W0 x + b0, optionally adapted by LoRA / DoRA / MoRA / DoMoRA.

  y = W' x + b' + [f_decomp(M f_comp(dropout(x)))]  with
  lora: W' = W0 + s A B, b' = b0;  dora: W' = paper Eq. 4, b' = b0 + bias_delta;
  mora: W' = W0, b' = b0;  domora: dora + the MoRA term (paper Eq. 6).
  """
  features: int
  adapter: AdapterSpec | None = None
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, x: jnp.ndarray, train: bool = False) -> jnp.ndarray:
    d_in = x.shape[-1]
    kernel = self.param('kernel', nn.initializers.lecun_normal(), (d_in, self.features))
    bias = self.param('bias', nn.initializers.zeros, (self.features,))
    dtype = self.dtype or x.dtype
    spec = self.adapter
    if spec is None:
      return jnp.dot(x.astype(dtype), kernel.astype(dtype)) + bias.astype(dtype)

    ad = _AdapterParams(spec, d_in, self.features, name=ADAPTER)()
    xc = x.astype(dtype)
    if train and spec.gradient_fence:
      xc, ad = gradient_fence(xc, ad)
    if spec.has_dora:
      weight = dora_weight(kernel, ad['lora_a'], ad['lora_b'], ad['magnitude_delta'],
                           spec.lora_scale, spec.dora_detach_norm)
      y = jnp.dot(xc, weight.astype(dtype)) + (bias + ad['bias_delta']).astype(dtype)
    else:
      y = jnp.dot(xc, kernel.astype(dtype)) + bias.astype(dtype)
      if spec.has_lora:
        low = jnp.dot(xc, ad['lora_a'].astype(dtype))
        y = y + spec.lora_scale * jnp.dot(low, ad['lora_b'].astype(dtype))
    if spec.has_mora:
      xm = nn.Dropout(rate=spec.mora_dropout)(xc, deterministic=not train)
      y = y + mora_delta(xm, ad['mora_m'], self.features, spec.mora_type)
    return y


# ----------------------------------------------------------------------------- merging


def merged_kernel_and_bias(kernel: jnp.ndarray, bias: jnp.ndarray, adapter: Mapping[str, Any], *,
                           mora_type: int = 6,
                           lora_alpha: float | None = None) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Fold one projection's adapter into a plain (kernel, bias).

  The kind is read from the leaves present and r from ``lora_a``'s shape; the MoRA type and
  LoRA alpha are not stored in the parameters, so pass the values the model was built with.
  The MoRA term is linear without bias, so its dense (in, out) matrix is the branch applied to
  the identity.
  """
  unknown = set(adapter) - {'lora_a', 'lora_b', 'magnitude_delta', 'bias_delta', 'mora_m'}
  if unknown:
    raise ValueError(f'merge: unknown adapter leaves {sorted(unknown)}')
  kernel = jnp.asarray(kernel, jnp.float32)
  bias = jnp.asarray(bias, jnp.float32)
  scale = 1.0
  if 'lora_a' in adapter and lora_alpha is not None:
    scale = lora_alpha / adapter['lora_a'].shape[1]
  if 'magnitude_delta' in adapter:
    new_kernel = dora_weight(kernel, adapter['lora_a'], adapter['lora_b'],
                             adapter['magnitude_delta'], scale)
    bias = bias + adapter['bias_delta']
  elif 'lora_a' in adapter:
    new_kernel = kernel + scale * (adapter['lora_a'] @ adapter['lora_b'])
  else:
    new_kernel = kernel
  if 'mora_m' in adapter:
    eye = jnp.eye(kernel.shape[0], dtype=jnp.float32)
    new_kernel = new_kernel + mora_delta(eye, adapter['mora_m'], kernel.shape[1], mora_type)
  return new_kernel, bias


def merge_adapters(params: Mapping[str, Any], *, mora_type: int = 6,
                   lora_alpha: float | None = None) -> dict[str, Any]:
  """Every ``{kernel, bias, adapter}`` node folded into ``{kernel, bias}``.

  The result is the parameter tree of the same architecture built with adapter kind 'none'
  (outputs agree to float rounding). Defaults are the reference's (type 6, scale 1).
  """
  def merge(node):
    if not isinstance(node, Mapping):
      return node
    if ADAPTER in node and 'kernel' in node:
      kernel, bias = merged_kernel_and_bias(node['kernel'], node['bias'], node[ADAPTER],
                                            mora_type=mora_type, lora_alpha=lora_alpha)
      rest = {k: merge(v) for k, v in node.items() if k not in ('kernel', 'bias', ADAPTER)}
      return {'kernel': kernel, 'bias': bias, **rest}
    return {k: merge(v) for k, v in node.items()}
  return merge(params)


# ----------------------------------------------------------------------------- checkpoints


def adapter_param_paths(flat_template: Mapping[str, Any]) -> tuple[str, ...]:
  """The '/'-joined paths under an ``adapter/`` sub-dict: pass them to ``fill_params``'s
  ``allow_missing`` when loading a plain (pretrained, adapter-free) checkpoint, since fresh
  adapters leave the output unchanged whatever W0 is."""
  return tuple(k for k in flat_template if f'/{ADAPTER}/' in f'/{k}')


def convert_adapter_state(state: Mapping[str, np.ndarray], torch_prefix: str,
                          flax_prefix: str) -> dict[str, np.ndarray]:
  """One torch Linear, plain or wrapped by the reference's DoRA / Vector_MoRA, to flat Flax keys.

  Every key ``{torch_prefix}.*`` belongs to this projection. Recognised layouts (suffixes):
  - plain Linear: ``weight``, ``bias`` -> ``kernel``, ``bias``;
  - DoRA: ``weight_m`` (out,1), ``weight_v`` (out,in), ``bias``, ``lora_A`` (r,in),
    ``lora_B`` (out,r) -> ``kernel`` = weight_v^T (frozen, the reference never trains V),
    ``bias`` = the trained bias, ``adapter/{lora_a,lora_b}`` transposed,
    ``adapter/magnitude_delta`` = weight_m - ||weight_v|| (row norms), ``adapter/bias_delta`` = 0;
  - Vector_MoRA around either: the above under ``base_layer.``, plus ``lora_A.weight``
    (r_hat, r_hat) -> ``adapter/mora_m`` (transposed).
  Raises CheckpointError naming the prefix and keys for anything else.
  """
  head = torch_prefix + '.'
  own = {k[len(head):]: np.asarray(v) for k, v in state.items() if k.startswith(head)}
  if not own:
    raise CheckpointError(f'no keys under {torch_prefix!r} for {flax_prefix}')
  out: dict[str, np.ndarray] = {}
  base = own
  if 'lora_A.weight' in own:
    m = own['lora_A.weight']
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
      raise CheckpointError(f'{torch_prefix}.lora_A.weight: MoRA M must be square, got {m.shape}')
    out[f'{flax_prefix}/{ADAPTER}/mora_m'] = np.ascontiguousarray(m.T)
    base = {k[len('base_layer.'):]: v for k, v in own.items() if k.startswith('base_layer.')}
    extra = sorted(k for k in own if k != 'lora_A.weight' and not k.startswith('base_layer.'))
    if extra:
      raise CheckpointError(f'{torch_prefix}: unexpected keys beside a MoRA wrapper: {extra}')
  keys = set(base)
  if keys == {'weight', 'bias'}:
    out[f'{flax_prefix}/kernel'] = np.ascontiguousarray(base['weight'].T)
    out[f'{flax_prefix}/bias'] = base['bias']
  elif keys == {'weight_m', 'weight_v', 'bias', 'lora_A', 'lora_B'}:
    v, g = base['weight_v'].astype(np.float32), base['weight_m'].astype(np.float32)
    d_out, d_in = v.shape
    if g.shape != (d_out, 1) or base['lora_A'].shape[1] != d_in or (
        base['lora_B'].shape != (d_out, base['lora_A'].shape[0])) or base['bias'].shape != (d_out,):
      raise CheckpointError(
          f'{torch_prefix}: inconsistent DoRA shapes weight_v {v.shape}, weight_m {g.shape}, '
          f'lora_A {base["lora_A"].shape}, lora_B {base["lora_B"].shape}, '
          f'bias {base["bias"].shape}')
    out[f'{flax_prefix}/kernel'] = np.ascontiguousarray(v.T)
    out[f'{flax_prefix}/bias'] = base['bias']
    out[f'{flax_prefix}/{ADAPTER}/lora_a'] = np.ascontiguousarray(base['lora_A'].T)
    out[f'{flax_prefix}/{ADAPTER}/lora_b'] = np.ascontiguousarray(base['lora_B'].T)
    out[f'{flax_prefix}/{ADAPTER}/magnitude_delta'] = g[:, 0] - np.linalg.norm(v, axis=1)
    out[f'{flax_prefix}/{ADAPTER}/bias_delta'] = np.zeros((d_out,), np.float32)
  else:
    where = f'{torch_prefix}.base_layer' if base is not own else torch_prefix
    raise CheckpointError(f'{where}: unrecognised Linear/DoRA layout, keys {sorted(keys)}')
  return out
