# SGE on Occ3D-Waymo with ResNet-50 (see sge_nusc_vov99.yaml for the switches). Waymo's
# dynamic classes (vehicle, pedestrian, cyclist, bicycle, motorcycle) decay in the state.
_base_: lags_waymo_r50.yaml
model:
  encoder:
    type: streaming
    fine: {num_queries: 8192}
    streaming: {num_new: 2048}
train:
  single: {warmup_frames: 7}               # f1p7
  multi: {warmup_frames: 5, clip_len: 3}   # f3p5
