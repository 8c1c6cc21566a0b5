"""Ablation, Table 2 row 2: DoRA only (paper Eq. 4: trainable magnitude, LoRA direction and bias).

    python train.py --config configs/ablations/dora.py --workdir runs/dora ...
"""

from configs.ablations._ablation import ablation_config


def get_config():
  return ablation_config('dora')
