# SGE at CPU scale on the synthetic "tiny" world: cpu_tiny.yaml's model and recipe with the
# streaming fine stream, K = 1024 slots (cpu_tiny's fine-query count) of which at least
# M = K/4 = 256 are fresh each frame (2048/8192 at paper scale). Only the encoder type and
# SGE's own depth-splatting loss differ from cpu_tiny.yaml: the two are compared on one recipe
# (docs/results_state.md).
#   python tools/train.py configs/cpu_tiny_sge.yaml --ti-arch cpu
_base_: cpu_tiny.yaml
model:
  encoder:
    type: streaming
    streaming: {num_new: 256}
  # depth splatting at 0.2 (paper scale: 1): at weight 1 it slowed the Gaussians' semantic loss at
  # this budget (docs/results_sge.md, the last section)
  loss: {depth_splat_weight: 0.2}
