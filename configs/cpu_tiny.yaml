# CPU scale on the synthetic "tiny" world (8 train / 2 val scenes of 40 frames, 6 cameras at 384x168,
# a 100x100x8 grid at 0.8 m). Generate the data first:
#   python tools/make_synthetic.py --preset tiny --format nuscenes --out data/synthetic_tiny --seed 0
# then train (2 CPU cores):
#   python tools/train.py configs/cpu_tiny.yaml --ti-arch cpu
# The model section is sgetaichi.models.presets.CPU_TINY plus image_pretrained.
data:
  format: nuscenes
  root: data/synthetic_tiny
  image_size: null            # the stored 384x168 (against 256x112: docs/results_levers.md, "A larger image")
  val: {split: val}
model:
  grid: {pc_range: [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size: 0.8}
  # the image part (backbone, neck, depth / context head, 2D head) pre-trained on the training
  # images alone (its runs: docs/recipe_history.md and docs/results_levers.md), made by
  #   python tools/pretrain_image.py configs/cpu_tiny.yaml --iters 2000 --out checkpoints/cpu_tiny_image.pth
  # (a path relative to the working directory, as data.root; evaluating a checkpoint does not read it).
  # The shipped file was pre-trained on the 256x112 render of the same world, before the tiny preset
  # moved to 384x168; every recipe run since loads that file (its convolutions take any image size)
  image_pretrained: checkpoints/cpu_tiny_image.pth
  backbone: {type: resnet_tiny, widths: [16, 32, 64, 128]}
  # stride 8 (C3 + C4 + C5): a 48x21 map per camera instead of 24x11 (measured: docs/results_levers.md)
  neck: {channels: 64, stride: 8}
  lifting: {depth_bins: 32, depth_min: 1.0, depth_max: 45.0, context_channels: 32, mid_channels: 64}
  pyramid: {blocks: [1, 1, 1], channels: [16, 32, 48], strides: [1, 2, 2], out_channels: 48}
  encoder:
    dim: 64
    coarse: {num_queries: 128}
    fine: {num_queries: 1024}
    point_transformer: {layers: 2, dim: 64, heads: 4, window: 256, deform_points: 4, ffn_ratio: 2.0}
    # the fine stream alone is decoded into Gaussians (the authors' SGE configs); the coarse queries
    # still run through the point transformer
    decode_streams: [fine]
  splat: {embed_dim: 32}
  fusion: {channels: 64, mid_channels: 16}
  decoder: {layers: 2, dim: 64, heads: 4, instance_queries: 48, semantic_queries: 16, deform_points: 4,
            ffn_ratio: 2.0}
  # voxel_semantic_weight: dense CE on the fused volume; thing_weight: thing voxels x5 in the dense
  # losses; image_semantic_weight: a 2D class loss on LiDAR-projected voxel labels (each measured on
  # its own: docs/results_levers.md); region observed: the dense and decoder losses count the voxels
  # that some frame of the clip saw, moved by the ego poses (docs/results_state.md, recipe R)
  loss: {num_points: 4096, voxel_semantic_weight: 5.0, thing_weight: 5.0, image_semantic_weight: 1.0,
         region: observed}
  # classes and occupancy from that voxel head, ids from the instance queries (a test-time choice,
  # against LaGS' mask fusion: docs/results_levers.md, "Classes from the voxel head"; the paper-scale
  # configs keep "queries")
  panoptic: {semantics: voxel_head}
train:
  batch_size: 1
  num_workers: 0              # no worker process (why: docs/recipe_history.md, "Training time")
  num_threads: 2              # both cores (set 1 when sharing them; docs/recipe_history.md)
  optimizer: {lr: 2.0e-3, backbone_lr: 2.0e-3, weight_decay: 0.01}   # a from-scratch backbone: one rate
  schedule: {warmup_iters: 20, warmup_ratio: 0.01, min_lr_ratio: 0.01}
  ema: {enabled: false}
  # warm-up in both stages, as the paper's f1p7: every single-frame sample is 2 warm-up frames
  # (the encoder only, no gradient) + 1 supervised, so SGE's carried state trains from the first
  # iteration; the per-frame model carries nothing and skips them (docs/sge.md, "Training: warm-up clips")
  single: {epochs: 1, max_iters: 1100, warmup_frames: 2, augment: {flip_prob: 0.5, max_rotation_deg: 5.0}}
  multi: {epochs: 1, max_iters: 80, clip_len: 2, warmup_frames: 2}
  log_interval: 5
  checkpoint_interval: 100
  keep_checkpoints: 2
eval:
  protocol: lags
  mask: camera
  # also the hidden-voxel figures (mIoU_hidden, IoU_hidden, by age): the synthetic world's labels are
  # complete behind occluders, so voxels the cameras saw earlier but not now can be scored (docs/data.md)
  hidden: true
