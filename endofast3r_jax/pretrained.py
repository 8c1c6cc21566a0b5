"""Public entry points to the foundation models, loaded from the official checkpoint files.

    from endofast3r_jax.pretrained import depth_anything_v2, reloc3r
    model, variables = depth_anything_v2('depth_anything_v2_vits.pth', head='relative')
    disparity = model.apply(variables, x)            # x: float32 NHWC, normalised by the caller
    model, variables = reloc3r('Reloc3r-512.pth', head='reloc3r')
    out = model.apply(variables, view1, view2)       # views: float32 NHWC in [-1, 1]
    model, variables = endofast3r('best_weights_2025')  # the released trained model
    disps = model.apply(variables, x01, method=model.disparities)  # x01: NHWC in [0, 1]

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


def released_config() -> Any:
  """``configs/scared.py`` (the paper's model, which the released files fit); it lives beside
  the package, so run from the repository root."""
  from configs import scared
  return scared.get_config()


def endofast3r(folder: str | Path, config: Any = None) -> tuple[nn.Module, dict]:
  """The trained Endo-FASt3r of the released folder (``depth_model.pth``, ``pose.pth``,
  ``position_encoder.pth``, ``position.pth``, ``transform_encoder.pth``, ``transform.pth``).

  ``config`` describes the model (default :func:`released_config`); its checkpoint paths are
  not read. Returns ``(EndoFASt3r, {'params', 'batch_stats'})`` of all four networks.
  """
  import jax
  import numpy as np
  from endofast3r_jax.models import endofast3r as model_lib
  from endofast3r_jax.weights.endofast3r import load_released
  config = config if config is not None else released_config()
  model = model_lib.build_model(config)
  shapes = jax.eval_shape(lambda rng: model_lib.init_variables(model, rng, config),
                          jax.random.PRNGKey(0))
  template = jax.tree.map(lambda s: np.broadcast_to(np.zeros((), s.dtype), s.shape), shapes)
  return model, jax.tree.map(jax.numpy.asarray, load_released(template, str(folder)))


def reloc3r(path: str | Path, head: str = 'reloc3r', **overrides: Any) -> tuple[nn.Module, dict]:
  """Reloc3r from ``Reloc3r-{224,512}.pth`` or ``model.safetensors``; head reloc3r | reloc3rx."""
  from endofast3r_jax.weights.reloc3r import load_reloc3r
  return load_reloc3r(path, head=head, **overrides)
