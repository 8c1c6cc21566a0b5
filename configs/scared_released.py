"""SCARED with the released reference code's own recipe (options.py): batch 12, 20 epochs, Adam
1e-4 decayed x0.1 at epoch 10 (StepLR 10 / 0.1). Everything else is configs/scared.py.

    python train.py --config configs/scared_released.py --workdir runs/scared_released \
        --config.data.root=/data/SCARED --config.model.depth.checkpoint=... (as configs/scared.py)
"""

from configs import scared


def get_config():
  config = scared.get_config()
  config.optim.batch_size = 12
  config.optim.epochs = 20
  config.optim.lr_step_epochs = 10
  config.optim.lr_gamma = 0.1
  return config
