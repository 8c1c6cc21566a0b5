"""Ablation, Table 2 row 1: DARES' Vector-LoRA, W0 x + B A x with per-block ranks (no alpha/r).

    python train.py --config configs/ablations/vector_lora.py --workdir runs/vector_lora ...
"""

from configs.ablations._ablation import ablation_config


def get_config():
  return ablation_config('vector_lora')
