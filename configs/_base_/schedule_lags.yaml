# The LaGS recipe: single-frame pre-training (12 epochs), then multi-frame tracking on clips
# (12 epochs), AdamW 2e-4 (backbone 2e-5), weight decay 0.01, one-cycle cosine after a
# 500-iteration linear warm-up from 1/3 of the rate, gradient clipping 35, EMA of the weights
# (decay 0.999 from step 3000), bf16 autocast on CUDA. Batch size is per GPU (the paper trains
# on 8 GPUs: torchrun --nproc_per_node=8). Where a value is our choice, the comment says why.
train:
  batch_size: 1
  num_workers: 4
  optimizer: {lr: 2.0e-4, backbone_lr: 2.0e-5, weight_decay: 0.01}
  # warm-up from lr / 3 (mmcv's warmup_ratio 1/3); min_lr_ratio 1e-3 is ours (the issue's LaGS
  # facts do not give the floor; 1e-3 is the usual mmdet3d CosineAnnealing one). Each stage runs
  # its own schedule, warm-up included.
  schedule: {warmup_iters: 500, warmup_ratio: 0.3333333333333333, min_lr_ratio: 1.0e-3}
  grad_clip: 35.0
  amp: auto
  # 0.999 from optimiser step 3000 (counted over both stages); before it the EMA copies the
  # weights, so no ramp (warmup: false). Evaluation reads the EMA weights (eval.use_ema).
  ema: {enabled: true, decay: 0.999, warmup: false, start_iter: 3000}
  # image_rescale: every camera's image by one factor in [0.47, 0.625] of its stored size (the
  # test-time resize of 1600x900 nuScenes to 800x320 is 0.5), cropped to data.image_size
  single: {epochs: 12, augment: {flip_prob: 0.5, max_rotation_deg: 5.0, image_rescale: [0.47, 0.625]}}
  # the clip stage: one factor per clip (ours: the rescale on here too, the 3D flip / rotation off
  # as before)
  multi: {epochs: 12, clip_len: 3, augment: {image_rescale: [0.47, 0.625]}}
  log_interval: 50
  checkpoint_interval: 2000
eval:
  protocol: lags
  mask: camera
