# SGE (streaming Gaussian encoding) on Occ3D-nuScenes with VoVNetV2-99: the per-frame
# baseline lags_nusc_vov99.yaml with the persistent fine stream, K = 8192 slots of which
# at least M = 2048 are fresh each frame. Ablations are one key each (see docs/sge.md):
#   model.encoder.streaming.emc=none|geometric          model.loss.depth_splat_weight=0
#   model.loss.consistency_weight=1.0                   model.encoder.streaming.policy=opacity|topk|multinomial_acc
#   model.encoder.streaming.beta=2                      model.encoder.fine.num_queries=K model.encoder.streaming.num_new=M
_base_: lags_nusc_vov99.yaml
model:
  encoder:
    type: streaming
    fine: {num_queries: 8192}
    streaming: {num_new: 2048}
train:
  # the paper's warm-up clips: f1p7 (7 warm-up frames, 1 supervised) in the single-frame
  # stage, f3p5 (5 warm-up, 3 supervised) in the clip stage
  single: {warmup_frames: 7}
  multi: {warmup_frames: 5, clip_len: 3}
