"""Depth Anything V2 Small inference latency: this Flax port (jit, warmed up) vs transformers.

Both models run on the same CPU in one process, with the same random weights, on raw
[0, 1] inputs at the Endo-FASt3r size 256x320 (batch 1 and 4), called in turn (JAX, torch,
JAX, ...; ``benchmarks/timing.py``). Reports each side's median and the median over rounds of
torch / JAX.

    python3 benchmarks/depth_inference.py [--repeats 10] [--threads N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import torch
import transformers

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import timing  # noqa: E402
from endofast3r_jax import xla_cpu  # noqa: E402
from endofast3r_jax.pretrained import depth_anything_v2  # noqa: E402

# What the entry points run with: convolutions through Eigen (endofast3r_jax/xla_cpu.py).
xla_cpu.apply_defaults()


def _hf_small() -> transformers.DepthAnythingForDepthEstimation:
  backbone = transformers.Dinov2Config(
      hidden_size=384, num_hidden_layers=12, num_attention_heads=6, patch_size=14,
      image_size=518, out_indices=[3, 6, 9, 12], apply_layernorm=True,
      reshape_hidden_states=False)
  config = transformers.DepthAnythingConfig(
      backbone_config=backbone, neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
      head_hidden_size=32, reassemble_factors=[4, 2, 1, 0.5], depth_estimation_type='relative',
      max_depth=1)
  return transformers.DepthAnythingForDepthEstimation(config).eval()


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--repeats', type=int, default=10)
  parser.add_argument('--threads', type=int, default=None, help='torch intra-op threads')
  args = parser.parse_args()
  if args.threads:
    torch.set_num_threads(args.threads)
  print('command: python3 ' + ' '.join(sys.argv))
  print(f'jax {jax.__version__} on {jax.devices()[0].platform}; torch {torch.__version__} '
        f'({torch.get_num_threads()} threads); transformers {transformers.__version__}')

  torch.manual_seed(0)
  hf = _hf_small()
  with tempfile.TemporaryDirectory() as tmp:
    hf.save_pretrained(tmp)
    model, variables = depth_anything_v2(Path(tmp) / 'model.safetensors', head='relative')
  apply = jax.jit(model.apply)

  print(f'{"input":>14} {"flax jit ms":>12} {"torch ms":>10} {"torch/flax":>11}')
  for batch in (1, 4):
    x = np.random.default_rng(0).uniform(0, 1, (batch, 256, 320, 3)).astype(np.float32)
    xj, xt = jnp.asarray(x), torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()

    def run_torch():
      with torch.inference_mode():
        return hf(pixel_values=xt).predicted_depth

    times = timing.alternating_ms(
        {'flax': lambda: apply(variables, xj).block_until_ready(), 'torch': run_torch},
        args.repeats)
    median = timing.medians(times)
    print(f'{f"{batch}x256x320":>14} {median["flax"]:12.1f} {median["torch"]:10.1f} '
          f'{timing.median_ratio(times["torch"], times["flax"]):11.2f}')


if __name__ == '__main__':
  main()
