# SGE at CPU scale on the synthetic "tiny" world: cpu_tiny.yaml's model and budget with the
# streaming fine stream, K = 1024 slots (cpu_tiny's fine-query count) of which at least
# M = K/4 = 256 are fresh each frame (2048/8192 at paper scale).
#   python tools/train.py configs/cpu_tiny_sge.yaml --ti-arch cpu
_base_: cpu_tiny.yaml
model:
  encoder:
    type: streaming
    streaming: {num_new: 256}
train:
  # the clip stage builds the state on 2 warm-up frames (encoder only, no gradient) before
  # its 2 supervised frames; the single-frame stage is cpu_tiny's (a fresh state per frame)
  multi: {warmup_frames: 2}
