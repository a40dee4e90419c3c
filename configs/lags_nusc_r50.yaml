# Per-frame Gaussian baseline (LaGS-style) on Occ3D-nuScenes with ResNet-50.
_base_: [_base_/nuscenes.yaml, _base_/schedule_lags.yaml, _base_/lags_model.yaml]
model:
  backbone: {type: resnet50}
