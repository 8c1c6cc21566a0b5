"""Every field of an Endo-FASt3r run, with its meaning. Other configs start from this one.

Override any field on the command line: ``--config.optim.learning_rate=3e-5``.
"""

import ml_collections

from endofast3r_jax import compile_cache

DEPTH_RANKS = (14, 14, 12, 12, 10, 10, 8, 8, 8, 8, 8, 8)
POSE_ENCODER_RANKS = (20, 20, 20, 18, 18, 18, 18, 18, 16, 16, 16, 16,
                      14, 14, 12, 12, 10, 10, 8, 8, 8, 8, 8, 8)
POSE_DECODER_RANKS = (14, 14, 12, 12, 10, 10, 8, 8, 8, 8, 8, 8)


def adapter_config(kind: str, ranks: tuple[int, ...]) -> ml_collections.ConfigDict:
  """One adapter family on a stack of blocks; ``ranks`` has one entry per block."""
  return ml_collections.ConfigDict({
      # none | lora | vector_lora | dora | mora | domora (the paper's DoMoRA, Eq. 5).
      'kind': kind,
      'ranks': ranks,
      # MoRA square size r_hat: 'same' uses the rank list (the reference); 'budget' uses
      # the MoRA paper's int(sqrt((in + out) * r) + 0.5), rounded down to even.
      'mora_rank_rule': 'same',
      # MoRA compress/decompress: 6 = RoPE rotation (the reference), 1 = sharing.
      'mora_type': 6,
      'mora_dropout': 0.01,
      # False: the reference's DoRA, gradient through the column norm.
      # True: the DoRA paper's detached norm.
      'dora_detach_norm': False,
      # LoRA scaling alpha / r; None means no scaling (the reference uses scale 1).
      'lora_alpha': None,
  })


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 1234
  c.workdir = ''
  # JAX's persistent compilation cache (train.py, eval.py, predict): a second run with the
  # same shapes loads its compiled programs instead of compiling them. '' turns it off.
  c.compile_cache_dir = compile_cache.DEFAULT_DIR

  # ---------------------------------------------------------------- data
  c.data = ml_collections.ConfigDict()
  c.data.dataset = 'scared'  # scared | hamlyn | stereomis | synthetic
  c.data.root = ''  # dataset root on disk (the SCARED layout for scared and synthetic)
  c.data.split_dir = ''  # '' = the splits shipped in endofast3r_jax/data/splits/<split>
  c.data.split = 'endovis'
  c.data.train_split = 'train_files.txt'
  c.data.val_split = 'val_files.txt'
  c.data.test_split = 'test_files.txt'
  c.data.gt_depths = ''  # gt_depths.npz from `python -m endofast3r_jax.data.scared export-gt`
  c.data.height = 256
  c.data.width = 320
  c.data.frame_ids = (0, -1, 1)
  c.data.image_ext = '.png'
  c.data.num_workers = 4  # host threads that decode and augment
  c.data.prefetch = 2  # batches queued ahead of the accelerator
  c.data.augment = ml_collections.ConfigDict({
      'flip_prob': 0.5,
      'vflip_prob': 0.0,  # vertical flips, as the horizontal ones; none in the reference
      'jitter_prob': 0.5,
      'brightness': (0.8, 1.2),
      'contrast': (0.8, 1.2),
      'saturation': (0.8, 1.2),
      'hue': (-0.1, 0.1),
  })
  # Used when dataset == 'synthetic' and the root holds no data yet, rendered at data.height x
  # data.width (docs/data.md). domain: endoscope (tissue, SCARED K) | foundation (generic
  # textures, varied field of view; e.g. 12 sequences x 80 frames).
  # held_out_frames: frames of the val and test sequences (0 = frames).
  c.data.synthetic = ml_collections.ConfigDict({
      'domain': 'endoscope', 'sequences': 8, 'frames': 150, 'held_out_frames': 0, 'seed': 0,
  })

  # ---------------------------------------------------------------- model
  # The released Endo-FASt3r folder (best_weights_2025.zip unpacked: depth_model.pth, pose.pth
  # and the four flow-net files) to fine-tune from; '' = model.*checkpoint* below. When set,
  # those paths must be empty.
  c.init_from = ''
  c.model = ml_collections.ConfigDict()
  # False: a run refuses to start while a checkpoint path below is empty (the method needs
  # the pretrained weights). True: an empty path starts that network from random weights.
  c.model.allow_random_init = False
  c.model.depth = ml_collections.ConfigDict({
      'variant': 'vits',  # vits | vitb | vitl (DINOv2 backbone of Depth Anything V2)
      'head': 'endofast3r',  # endofast3r (multi-scale sigmoid) | relative (zero-shot DA V2)
      # hf: transformers' DINOv2 interpolation (explicit size, what Endo-FASt3r runs);
      # original: the Depth-Anything-V2 repository's scale_factor=(n+0.1)/37 rule.
      'pos_embed_interpolation': 'hf',
      # HF safetensors or depth_anything_v2_vits.pth; '' = random init (model.allow_random_init)
      'checkpoint': '',
      'min_depth': 0.1,
      'max_depth': 150.0,
      # none: the [0, 1] frame as is (the reference); imagenet: DA V2's own input normalisation.
      'input_normalization': 'none',
      # True: before the first step, map the head's last conv to a·z + b so that the sigmoid
      # head reproduces the relative head's depth up to scale on training frames, no labels
      # (pretrained.calibrate_depth_head; docs/training.md). False: the reference's start.
      'calibrate_head': False,
      # Overrides of the variant's sizes for the demo and tests (None = the variant's real size).
      'width': None, 'depth': None, 'num_heads': None, 'features': None,
      'out_channels': None, 'out_indices': None,
      'adapter': adapter_config('domora', DEPTH_RANKS),
  })
  c.model.pose = ml_collections.ConfigDict({
      'head': 'reloc3rx',  # reloc3rx (axis-angle, the paper) | reloc3r (9-D + SVD)
      'checkpoint': '',  # Reloc3r-512.pth or model.safetensors; '' as the depth checkpoint
      'image_height': 400,  # Reloc3r input after resize to 512 wide and centre crop
      'image_width': 512,
      'enc_width': 1024, 'enc_depth': 24, 'enc_heads': 16,
      'dec_width': 768, 'dec_depth': 12, 'dec_heads': 12,
      'mlp_ratio': 4,
      'head_width': 1024,
      # Reloc3rX multiplies axis-angle and translation by 0.001 (the reference's
      # convert_pose_to_4x4), which suits a pretrained trunk and SCARED's motion.
      'head_output_scale': 0.001,
      # True: before the first step, fit the fresh Reloc3rX head to the translation directions
      # that the checkpoint's own 9-D head reads from the same tokens, at a step length
      # searched on the reprojection loss of the (calibrated) depth, no rotation; no labels
      # (pretrained.calibrate_pose_head; docs/training.md). False: the reference's fresh head.
      'calibrate_head': False,
      'adapter_encoder': adapter_config('domora', POSE_ENCODER_RANKS),
      'adapter_decoder': adapter_config('domora', POSE_DECODER_RANKS),
  })
  c.model.flow = ml_collections.ConfigDict({
      # AF-SfMLearner Model_trained_end_to_end/*.pth; '' as the depth checkpoint.
      'position_encoder_checkpoint': '',
      'position_checkpoint': '',
      'transform_encoder_checkpoint': '',
      'transform_checkpoint': '',
      'resnet_layers': 18,
      'resnet_width': 64,  # ResNet-18's; smaller only for the demo and tests
      'decoder_channels': (16, 32, 64, 128, 256),
  })

  # ---------------------------------------------------------------- trainable partition
  # Regexes over '/'-joined parameter paths of {'depth','pose','optical_flow','appearance_flow'}.
  # A leaf is trainable when any pattern matches it fully; every other leaf is frozen
  # (zero update, no optimizer state).
  c.trainable = ml_collections.ConfigDict({
      'depth': (r'depth/.*/adapter/.*', r'depth/neck/.*', r'depth/head/.*'),
      'pose': (r'pose/.*/adapter/.*', r'pose/patch_embed/.*', r'pose/dec_norm/.*',
               r'pose/head/.*'),
      'appearance_flow': (r'appearance_flow/.*',),
      'optical_flow': (r'optical_flow/.*',),
  })

  # ---------------------------------------------------------------- loss (docs/objective.md)
  c.loss = ml_collections.ConfigDict({
      'ssim_weight': 0.9,  # reprojection = 0.9 (1 - MS-SSIM) + 0.1 L1
      'transform_constraint_weight': 0.01,
      'transform_smoothness_weight': 0.01,
      'disparity_smoothness_weight': 1e-4,
      'flow_smoothness_weight': 1e-3,
      'occlusion_threshold': 0.95,
      'num_scales': 4,
      # Optical-flow warp (SpatialTransformer): False = what the released code does under
      # PyTorch >= 1.3 (grid_sample's default); True = AF-SfMLearner's intent (coordinates
      # normalised by size - 1, zero flow = identity). docs/objective.md.
      'flow_align_corners': False,
      # Pose-network inputs. 'reference': Reloc3rX(view1 = source f, view2 = target) for every
      # source, used as is (Endo-FASt3r). 'temporal': Monodepth2's order, the earlier frame
      # first and the result inverted for sources after the target, so one forward motion has
      # one sign (what a pose head trained from random weights can learn first).
      'pose_input_order': 'reference',
      # Where T_f comes from. 'network': the pose network (the method). 'ground_truth': the
      # batch's GT relative poses (synthetic and StereoMIS training frames), an oracle ablation
      # that bounds what the depth module learns; GT translation (mm) is multiplied by
      # ground_truth_translation_scale to sit inside the depth net's [min_depth, max_depth].
      'pose_source': 'network',
      'ground_truth_translation_scale': 1.0,
  })

  # ---------------------------------------------------------------- optimisation
  c.optim = ml_collections.ConfigDict({
      'batch_size': 4,  # global batch, whatever the device count
      'epochs': 10,
      'learning_rate': 1e-4,
      'lr_step_epochs': 10,  # StepLR step size
      'lr_gamma': 0.1,
      'grad_clip_norm': 1.0,
      'max_consecutive_skips': 20,  # stop after this many non-finite updates in a row
      'steps_per_epoch': None,  # None = len(train split) // batch_size
      # A network's trainable leaves get a zero update for its phase's first N optimizer
      # updates; Adam's moments still accumulate (0 = from the first step, the reference).
      'hold_steps': ml_collections.ConfigDict(
          {'depth': 0, 'pose': 0, 'appearance_flow': 0, 'optical_flow': 0}),
  })

  # ---------------------------------------------------------------- precision and memory
  c.precision = ml_collections.ConfigDict({
      'backbone_dtype': 'float32',  # float32 | bfloat16 (frozen backbones' compute)
      'remat': False,  # rematerialise the frozen transformer blocks
      # Make each block's backward finish its adapter gradients before the block below starts
      # (adapters.gradient_fence): XLA otherwise defers them to the end of the backward pass.
      'gradient_fence': False,
      # Run each stretch of neighbouring blocks that share a DoMoRA rank as one loop: a smaller
      # program that compiles, and loads from the cache, faster. False unrolls it (the same
      # values; XLA's cost analysis then counts every block). docs/training.md.
      'loop_blocks': True,
  })

  # ---------------------------------------------------------------- checkpoints
  c.checkpoint = ml_collections.ConfigDict({
      'every_steps': 500,
      'keep': 3,
      'best_metric': 'abs_rel',  # validation metric that picks the best checkpoint
      'async_save': True,
  })

  # ---------------------------------------------------------------- logging
  c.logging = ml_collections.ConfigDict({
      'every_steps': 20,
      'images_every_steps': 500,  # depth colour maps to TensorBoard and workdir/images
      'tensorboard': True,
      'csv': True,
      'progress_bar': True,
  })

  # ---------------------------------------------------------------- devices
  c.devices = ml_collections.ConfigDict({
      # Multi-host: set coordinator_address (or rely on the cluster environment that
      # jax.distributed.initialize() auto-detects) to start jax.distributed.
      'distributed': False,
      'coordinator_address': '',
      'num_processes': None,
      'process_id': None,
      'local_device_ids': None,
  })

  # ---------------------------------------------------------------- evaluation
  c.eval = ml_collections.ConfigDict({
      'batch_size': 16,
      'pose_sequences': (1, 2),
      'snippet_length': 5,
      'min_depth': 1e-3,
      'max_depth': 150.0,
      'export_images': True,
      # Zero-shot rows (eval.py --dav2_checkpoint / --reloc3r_checkpoint): DA V2's keep-aspect
      # input size (518 for the official models) and Reloc3r's long side (512 for Reloc3r-512).
      # The networks' sizes are model.depth's overrides and model.pose's.
      'zero_shot_depth_input_size': 518,
      'zero_shot_pose_width': 512,
      # Validate once before the first step too: the baseline of the starting weights.
      'validate_at_start': True,
  })
  return c
