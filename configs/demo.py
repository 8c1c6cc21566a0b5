"""The embedded default: a small Endo-FASt3r on the generated synthetic endoscopy dataset.

It needs no downloads and trains and evaluates on 2 CPU cores in minutes:

    python -m endofast3r_jax.data.synthetic --out data/synthetic
    python train.py --config configs/demo.py --workdir runs/demo
    python eval.py --config configs/demo.py --checkpoint runs/demo

The architecture is the real one (DINOv2 + DPT depth, CroCo/Reloc3r pose with the Reloc3rX
head, DoMoRA adapters, the AF-SfMLearner flow nets), at reduced width and depth and at
128x160 instead of 256x320. Weights start random: there is nothing to download.
"""

from configs import default


def get_config():
  config = default.get_config()
  config.data.dataset = 'synthetic'
  config.data.root = 'data/synthetic'
  config.data.split = 'synthetic'
  config.data.height = 128
  config.data.width = 160
  config.data.num_workers = 2
  config.model.allow_random_init = True

  depth = config.model.depth
  depth.width, depth.depth, depth.num_heads = 96, 4, 3
  depth.features, depth.out_channels, depth.out_indices = 32, (24, 48, 96, 96), (0, 1, 2, 3)
  depth.adapter.ranks = (8, 8, 4, 4)

  pose = config.model.pose
  pose.image_height, pose.image_width = 128, 160
  pose.enc_width, pose.enc_depth, pose.enc_heads = 96, 4, 3
  pose.dec_width, pose.dec_depth, pose.dec_heads = 64, 2, 2
  pose.head_width = 64
  # A random-init Reloc3rX head at the reference's 0.001 predicts ~5e-4 of motion and cannot grow
  # to the synthetic camera's in 160 steps; 0.03 starts it at about the right translation and
  # rotation for depths inside [min_depth, max_depth]. Monodepth2's input order lets one forward
  # motion have one sign (README, "The embedded demo").
  pose.head_output_scale = 0.03
  config.loss.pose_input_order = 'temporal'
  pose.adapter_encoder.ranks = (8, 8, 4, 4)
  pose.adapter_decoder.ranks = (4, 4)

  config.model.flow.resnet_width = 16
  config.model.flow.decoder_channels = (8, 16, 16, 32, 64)

  # With no pretrained weights a frozen backbone is only a random projection, so the demo
  # trains every depth and pose parameter (adapters included); with the official checkpoints
  # keep the paper's partition from default.py.
  config.trainable.depth = (r'depth/.*',)
  config.trainable.pose = (r'pose/.*',)

  config.optim.batch_size = 4
  config.optim.epochs = 4
  config.optim.steps_per_epoch = 40
  config.optim.lr_step_epochs = 3
  config.optim.learning_rate = 3e-4

  config.checkpoint.every_steps = 40
  config.logging.every_steps = 10
  config.logging.images_every_steps = 40
  config.eval.batch_size = 8
  return config
