"""3x3 convolutions of this project's shapes, forward and gradient: XLA:CPU against torch.

The shapes are those of the flow nets (AF-SfMLearner's ResNet-18 encoder and U-Net decoder) at
the demo's 128x160 and the paper's 256x320, and of DA V2 Small's DPT head, NHWC, float32, each
padded as the network pads it: the decoders' ``Conv3x3`` reflection-pads and then convolves
'VALID', the others pad with zeros inside the convolution. JAX runs jitted and warmed up,
in turn with torch (``benchmarks/timing.py``), under whatever ``XLA_FLAGS`` the process has:
the entry points' default (convolutions through Eigen, ``endofast3r_jax/xla_cpu.py``) unless
they set the YNNPACK fusions themselves. Compare the libraries in two runs:

    python benchmarks/convolution.py
    XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=individual_dot,individual_convolution \\
        python benchmarks/convolution.py
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import timing  # noqa: E402
from endofast3r_jax import xla_cpu  # noqa: E402

xla_cpu.apply_defaults()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

# (batch, height, width, in channels, out channels, padding)
SHAPES = (
    (16, 64, 80, 32, 16, 'reflect'),    # demo flow decoder, upconv_1_1 (16 calls stacked)
    (16, 128, 160, 8, 8, 'reflect'),    # demo flow decoder, full resolution
    (16, 64, 80, 64, 64, 'zeros'),      # paper flow encoder, layer1
    (16, 128, 160, 96, 32, 'reflect'),  # paper flow decoder, upconv_1_1
    (4, 144, 176, 64, 32, 'zeros'),     # DA V2 Small's DPT head at 256x320
)


def _conv(x, w, padding: str):
  if padding == 'reflect':
    x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode='reflect')
  return jax.lax.conv_general_dilated(x, w, (1, 1), 'VALID' if padding == 'reflect' else 'SAME',
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'))


def _torch_conv(x, w, padding: str):
  if padding == 'reflect':
    return torch.nn.functional.conv2d(torch.nn.functional.pad(x, (1, 1, 1, 1), mode='reflect'), w)
  return torch.nn.functional.conv2d(x, w, padding=1)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument('--repeats', type=int, default=5)
  args = parser.parse_args()
  print(f'XLA_FLAGS={os.environ.get("XLA_FLAGS", "")!r}; torch threads {torch.get_num_threads()}')
  forward = jax.jit(_conv, static_argnums=2)
  gradient = jax.jit(jax.grad(lambda x, w, p: _conv(x, w, p).sum(), argnums=(0, 1)),
                     static_argnums=2)
  print(f'{"shape B,H,W,Cin->Cout, pad":>32} | {"fwd ms jax / torch":>20} | '
        f'{"grad ms jax / torch":>20} | {"jax fwd GFLOP/s":>15}')
  rng = np.random.default_rng(0)
  for batch, height, width, c_in, c_out, padding in SHAPES:
    x = rng.standard_normal((batch, height, width, c_in), np.float32)
    w = rng.standard_normal((3, 3, c_in, c_out), np.float32) / (3 * c_in**0.5)
    xj, wj = jax.device_put(x), jax.device_put(w)
    np.testing.assert_allclose(  # the same convolution on both sides
        np.asarray(forward(xj, wj, padding)).transpose(0, 3, 1, 2),
        _torch_conv(torch.from_numpy(x.transpose(0, 3, 1, 2).copy()),
                    torch.from_numpy(w.transpose(3, 2, 0, 1).copy()), padding).numpy(),
        rtol=1e-3, atol=1e-3)
    xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy()).requires_grad_()
    wt = torch.from_numpy(w.transpose(3, 2, 0, 1).copy()).requires_grad_()

    def torch_forward():
      with torch.no_grad():
        _torch_conv(xt, wt, padding)

    def torch_gradient():
      torch.autograd.grad(_torch_conv(xt, wt, padding).sum(), (xt, wt))

    fwd = timing.alternating_ms(
        {'jax': lambda: forward(xj, wj, padding).block_until_ready(), 'torch': torch_forward},
        args.repeats)
    grd = timing.alternating_ms(
        {'jax': lambda: jax.block_until_ready(gradient(xj, wj, padding)),
         'torch': torch_gradient}, args.repeats)
    (jf, tf), (jg, tg) = (timing.medians(times).values() for times in (fwd, grd))
    flop = 2 * batch * height * width * 9 * c_in * c_out
    shape = f'{batch},{height},{width},{c_in}->{c_out}, {padding}'
    print(f'{shape:>32} | {jf:8.1f} / {tf:8.1f}   | {jg:8.1f} / {tg:8.1f}   | '
          f'{flop / jf / 1e6:15.0f}', flush=True)


if __name__ == '__main__':
  main()
