"""The embedded default: the paper's setup in miniature, on generated data, with no downloads.

Like Endo-FASt3r, it adapts two foundation models that were trained with supervision on other
data: a small Depth Anything V2 and a small Reloc3r, pretrained on the synthetic *foundation*
domain (``make foundation``; the files ship in ``endofast3r_jax/data/foundation/`` in the
official checkpoint formats and load through the same importers as the real weights). The
run adapts them self-supervised on the synthetic *endoscope* domain with the paper's
partition: the backbones stay frozen; DoMoRA, the DPT neck and head, Reloc3r's patch_embed,
dec_norm and the fresh Reloc3rX head train. The flow nets have no small checkpoint and start
from random weights (``model.allow_random_init``). ::

    python -m endofast3r_jax.data.synthetic --out data/endoscope --height 128 --width 160 \
        --held_out_frames 450
    python train.py --config configs/demo.py --workdir runs/demo
    python eval.py --config configs/demo.py --checkpoint runs/demo \
        --dav2_checkpoint endofast3r_jax/data/foundation/depth_anything_v2_mini.safetensors \
        --reloc3r_checkpoint endofast3r_jax/data/foundation/reloc3r_mini.safetensors

The architecture is the real one at reduced width and depth, at 128x160 instead of 256x320.
"""

import pathlib

from configs import default

FOUNDATION = pathlib.Path(__file__).resolve().parent.parent / 'endofast3r_jax/data/foundation'


def get_config():
  config = default.get_config()
  config.data.dataset = 'synthetic'
  config.data.root = 'data/endoscope'
  config.data.split = 'synthetic'
  config.data.height = 128
  config.data.width = 160
  config.data.num_workers = 2
  config.data.synthetic.domain = 'endoscope'
  # The val and test sequences, which are also the pose-test trajectories, are 450 frames long
  # (SCARED's: 410 and 833); over 150, one trajectory's lead or lag says little (docs/data.md).
  config.data.synthetic.held_out_frames = 450
  # Vertical flips as well as the reference's horizontal ones: without them the adapted pose
  # drifts to a systematic downward offset of its translation directions (docs/training.md,
  # "The adapted pose's vertical offset").
  config.data.augment.vflip_prob = 0.5
  config.model.allow_random_init = True  # the flow nets only
  config.model.depth.checkpoint = str(FOUNDATION / 'depth_anything_v2_mini.safetensors')
  config.model.pose.checkpoint = str(FOUNDATION / 'reloc3r_mini.safetensors')

  depth = config.model.depth
  depth.width, depth.depth, depth.num_heads = 96, 4, 3
  depth.features, depth.out_channels, depth.out_indices = 32, (24, 48, 96, 96), (0, 1, 2, 3)
  depth.adapter.ranks = (8, 8, 4, 4)
  # The mini foundation model saw only DA V2's normalised input; unlike the real DA V2 it does
  # not tolerate raw [0, 1] frames (docs/training.md, "The embedded demo").
  depth.input_normalization = 'imagenet'
  # The sigmoid head re-reads the relative head: calibrated, it starts at the foundation model's
  # own depth instead of a flattened copy (docs/training.md, "The embedded demo").
  depth.calibrate_head = True

  pose = config.model.pose
  pose.image_height, pose.image_width = 128, 160
  pose.enc_width, pose.enc_depth, pose.enc_heads = 96, 4, 3
  pose.dec_width, pose.dec_depth, pose.dec_heads = 64, 2, 2
  pose.head_width = 64
  # A random-init Reloc3rX head at the reference's 0.001 predicts ~5e-4 of motion and cannot grow
  # to the synthetic camera's within the run; 0.03 starts it at about the right translation and
  # rotation for depths inside [min_depth, max_depth]. Monodepth2's input order lets one forward
  # motion have one sign (README, "The embedded demo").
  pose.head_output_scale = 0.03
  # The fresh head starts from the foundation model's own translation directions, as the depth
  # head starts from its depth (docs/training.md, "The embedded demo").
  pose.calibrate_head = True
  config.loss.pose_input_order = 'temporal'
  pose.adapter_encoder.ranks = (8, 8, 4, 4)
  pose.adapter_decoder.ranks = (4, 4)

  # The finest scale only (the reference: 4): the four cost 1.8x the step's time, and the
  # adapted depth is a little worse without them (docs/training.md, "The embedded demo").
  config.loss.num_scales = 1

  config.model.flow.resnet_width = 16
  config.model.flow.decoder_channels = (8, 16, 16, 32, 64)

  config.optim.batch_size = 4
  # 250 steps. As in the paper's 10 epochs (configs/scared.py), the step decay does not fire
  # within the run: the learning rate stays 1e-4 throughout.
  config.optim.epochs = 5
  config.optim.steps_per_epoch = 50
  config.optim.lr_step_epochs = 5
  config.optim.learning_rate = 1e-4  # the paper's; 3e-4 wrecks the pretrained neck and head
  # The depth waits while the fresh pose head and the random flow nets find their feet: early
  # updates against their poses and targets pull the calibrated depth away (docs/training.md).
  config.optim.hold_steps.depth = 100

  config.checkpoint.every_steps = 50
  config.logging.every_steps = 10
  config.logging.images_every_steps = 50
  config.eval.batch_size = 8
  # The zero-shot rows run the foundation models at the demo's size (128x160 -> 126x154 for DA V2).
  config.eval.zero_shot_depth_input_size = 126
  config.eval.zero_shot_pose_width = 160
  return config
