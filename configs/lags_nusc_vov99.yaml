# Per-frame Gaussian baseline (LaGS-style) on Occ3D-nuScenes with VoVNetV2-99.
# Paper-scale model: every model key at its default (sgetaichi.models.DEFAULTS).
# Pretrained backbone weights: model.backbone.pretrained=/path/to/vovnet99.pth
_base_: [_base_/nuscenes.yaml, _base_/schedule_lags.yaml]
model:
  backbone: {type: vovnet99}
