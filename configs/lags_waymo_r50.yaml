# Per-frame Gaussian baseline (LaGS-style) on Occ3D-Waymo (5 cameras, 704x256) with ResNet-50.
# Occ3D-Waymo uses the same 80 m x 80 m x 6.4 m grid at 0.4 m as Occ3D-nuScenes.
_base_: [_base_/waymo.yaml, _base_/schedule_lags.yaml, _base_/lags_model.yaml]
model:
  backbone: {type: resnet50}
  grid: {pc_range: [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], voxel_size: 0.4}
train:
  # ours: the rescale factors are of the stored image size, and Waymo's 1920-wide images go to
  # 704 wide at test time (s = 0.367, not nuScenes' 0.5), so the nuScenes range [0.47, 0.625]
  # becomes the same zoom around the test scale, 0.367 x [0.94, 1.25]
  single: {augment: {image_rescale: [0.345, 0.458]}}
  multi: {augment: {image_rescale: [0.345, 0.458]}}
