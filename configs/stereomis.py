"""StereoMIS sequence P3, frames 9,780-10,980, with poses from the endoscope kinematics.

    python eval.py --config configs/stereomis.py --checkpoint runs/scared --config.data.root=/data/StereoMIS
"""

from configs import default


def get_config():
  config = default.get_config()
  config.data.dataset = 'stereomis'
  config.data.split = 'stereomis'
  config.data.stereomis = dict(sequence='P3', first_frame=9780, last_frame=10980)
  return config
