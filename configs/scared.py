"""SCARED (EndoVis 2019), the paper's settings: Endo-FASt3r with DoMoRA and Reloc3rX.

    python train.py --config configs/scared.py --workdir runs/scared \
        --config.data.root=/data/SCARED \
        --config.model.depth.checkpoint=/weights/depth_anything_v2_vits.pth \
        --config.model.pose.checkpoint=/weights/Reloc3r-512.pth \
        --config.model.flow.position_encoder_checkpoint=/weights/af/position_encoder.pth ...

The paper: batch 4, 10 epochs, Adam 1e-4 decayed x0.1 every 10 epochs, clipping 1.0. Within
10 epochs that step decay never fires: the learning rate stays 1e-4 for the whole run. The
released reference code (options.py) trains 20 epochs at batch 12, so its decay fires at epoch
10: configs/scared_released.py.

It refuses to start until every checkpoint path above is given (model.allow_random_init).
"""

from configs import default


def get_config():
  config = default.get_config()
  config.data.dataset = 'scared'
  config.data.split = 'endovis'
  config.data.gt_depths = ''  # e.g. /data/SCARED/gt_depths.npz from the export-gt command
  return config
