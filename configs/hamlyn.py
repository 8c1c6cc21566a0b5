"""Hamlyn (the rectified Endo-Depth-and-Motion release): zero-shot depth evaluation.

The paper (like EndoDAC) evaluates Hamlyn with models trained on SCARED; see docs/data.md for
the expected layout and docs/evaluation.md for the protocol.

    python eval.py --config configs/hamlyn.py --checkpoint runs/scared --config.data.root=/data/hamlyn
"""

from configs import default


def get_config():
  config = default.get_config()
  config.data.dataset = 'hamlyn'
  config.data.split = 'hamlyn'
  return config
