# Per-frame Gaussian baseline (LaGS-style) on Occ3D-Waymo (5 cameras, 704x256) with ResNet-50.
# Occ3D-Waymo uses the same 80 m x 80 m x 6.4 m grid at 0.4 m as Occ3D-nuScenes.
_base_: [_base_/waymo.yaml, _base_/schedule_lags.yaml, _base_/lags_model.yaml]
model:
  backbone: {type: resnet50}
  grid: {pc_range: [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size: 0.4}
