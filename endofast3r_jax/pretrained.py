"""Public entry points to the foundation models, loaded from the official checkpoint files.

    from endofast3r_jax.pretrained import depth_anything_v2, reloc3r
    model, variables = depth_anything_v2('depth_anything_v2_vits.pth', head='relative')
    disparity = model.apply(variables, x)            # x: float32 NHWC, normalised by the caller
    model, variables = reloc3r('Reloc3r-512.pth', head='reloc3r')
    out = model.apply(variables, view1, view2)       # views: float32 NHWC in [-1, 1]

Nothing is downloaded: pass the path of a file you have.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import flax.linen as nn


def depth_anything_v2(path: str | Path, head: str = 'relative',
                      **overrides: Any) -> tuple[nn.Module, dict]:
  """Depth Anything V2 from HF safetensors or the original ``depth_anything_v2_vit*.pth``."""
  from endofast3r_jax.weights.depth_anything import load_depth_anything_v2
  return load_depth_anything_v2(path, head=head, **overrides)


def reloc3r(path: str | Path, head: str = 'reloc3r', **overrides: Any) -> tuple[nn.Module, dict]:
  """Reloc3r from ``Reloc3r-{224,512}.pth`` or ``model.safetensors``; head reloc3r | reloc3rx."""
  from endofast3r_jax.weights.reloc3r import load_reloc3r
  return load_reloc3r(path, head=head, **overrides)
