# Occ3D-nuScenes, 6 cameras at 800x320 (W x H). Dataset layout: see sgetaichi.data.
data:
  format: nuscenes
  root: data/nuscenes
  image_size: [320, 800]      # (H, W)
  instances_root: null        # panoptic instance labels beside the Occ3D gts (see sgetaichi.data)
  val: {split: val}
