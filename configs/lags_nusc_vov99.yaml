# Per-frame Gaussian baseline (LaGS-style) on Occ3D-nuScenes with VoVNetV2-99.
# Paper-scale model: sgetaichi.models.DEFAULTS with the LaGS decoder, tracker and losses of _base_/lags_model.yaml.
# Pretrained backbone weights: model.backbone.pretrained=/path/to/vovnet99.pth
_base_: [_base_/nuscenes.yaml, _base_/schedule_lags.yaml, _base_/lags_model.yaml]
model:
  backbone: {type: vovnet99}
