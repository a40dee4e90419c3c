# SGE at CPU scale on the synthetic "tiny" world: cpu_tiny.yaml's model and budget with the
# streaming fine stream, K = 1024 slots (cpu_tiny's fine-query count) of which at least
# M = K/4 = 256 are fresh each frame (2048/8192 at paper scale).
#   python tools/train.py configs/cpu_tiny_sge.yaml --ti-arch cpu
_base_: cpu_tiny.yaml
model:
  encoder:
    type: streaming
    streaming: {num_new: 256}
  # depth splatting at 0.2 (paper scale: 1): at weight 1 it slowed the Gaussians' semantic loss at
  # this budget (docs/results_sge.md, the last section)
  loss: {depth_splat_weight: 0.2}
train:
  # the carried state trains only in the clip stage (the single-frame stage starts every frame
  # from a fresh state), so SGE moves 150 single-frame iterations into 60 more clip iterations:
  # 950 + 140 against cpu_tiny's 1100 + 80, at about the same CPU time (its seeds: docs/results_sge.md).
  # Each clip builds the state on 2 warm-up frames (encoder only, no gradient)
  # before its 2 supervised frames.
  single: {max_iters: 950}
  multi: {max_iters: 140, warmup_frames: 2}
