"""The paper's Table 2 ablation: configs/scared.py with one adapter family on every adapted layer.

Each row keeps the Reloc3rX pose head and the reference placement (depth: DINOv2 query and value
of all 12 blocks; pose: the fused self-attention qkv of the 24 encoder and 12 decoder blocks)
and the rank vectors of configs/default.py; only ``kind`` changes. Table 2's first row, DARES,
pairs Vector-LoRA depth with a ResNet PoseNet; here Vector-LoRA runs with Reloc3rX too, so the
four rows differ in the adapter alone.
"""

import ml_collections

from configs import scared


def ablation_config(kind: str) -> ml_collections.ConfigDict:
  config = scared.get_config()
  config.model.pose.head = 'reloc3rx'
  for adapter in (config.model.depth.adapter, config.model.pose.adapter_encoder,
                  config.model.pose.adapter_decoder):
    adapter.kind = kind
  return config
