"""Ablation, Table 2 row 3: MoRA only (paper Eq. 3: square M, RoPE compression, r_hat = r).

    python train.py --config configs/ablations/mora.py --workdir runs/mora ...
"""

from configs.ablations._ablation import ablation_config


def get_config():
  return ablation_config('mora')
