# The LaGS recipe: single-frame pre-training, then multi-frame tracking on clips,
# AdamW 2e-4 (backbone 2e-5), weight decay 0.01, one-cycle cosine with linear
# warm-up, gradient clipping 35, bf16 autocast on CUDA. Batch size is per GPU
# (the paper trains on 8 GPUs: torchrun --nproc_per_node=8).
train:
  batch_size: 1
  num_workers: 4
  optimizer: {lr: 2.0e-4, backbone_lr: 2.0e-5, weight_decay: 0.01}
  schedule: {warmup_iters: 500, warmup_ratio: 1.0e-3, min_lr_ratio: 1.0e-3}
  grad_clip: 35.0
  amp: auto
  ema: {enabled: false}
  single: {epochs: 24, augment: {flip_prob: 0.5, max_rotation_deg: 5.0}}
  multi: {epochs: 6, clip_len: 3}
  log_interval: 50
  checkpoint_interval: 2000
eval:
  protocol: lags
  mask: camera
