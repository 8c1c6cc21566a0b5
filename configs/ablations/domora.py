"""Ablation, Table 2 row 4: DoMoRA (paper Eq. 6: DoRA + MoRA on the same input) = configs/scared.py.

    python train.py --config configs/ablations/domora.py --workdir runs/domora ...
"""

from configs.ablations._ablation import ablation_config


def get_config():
  return ablation_config('domora')
