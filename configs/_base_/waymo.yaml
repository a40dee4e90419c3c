# Occ3D-Waymo, 5 cameras at 704x256 (W x H).
data:
  format: waymo
  root: data/waymo
  image_size: [256, 704]      # (H, W)
  val: {split: val}
