# The LaGS per-frame model as the paper's baseline rows use it: decoder, fusion, tracker, losses
# and matching (values from LaGS's configs). sgetaichi.models.DEFAULTS keeps, for these keys, the
# earlier behaviour that checkpoints/cpu_tiny.pth was trained with; the paper-scale configs include
# this file. Where a value is our choice, the comment says why.
model:
  encoder:
    # fine queries sampled from pyramid level L0 (stride 1, 32 channels), not from the UNet output
    fine: {source_level: 0}
    # sliding-window attention over the Hilbert order: every Gaussian sees |i - j| <= 512; the
    # Gaussian heads decode the second-to-last layer's output (decode_layer -2). The last of the
    # 4 layers is still built (same parameters as with -1) but not run and frozen (ours: its output
    # would feed nothing, so skipping it gives the same numbers without its cost)
    point_transformer: {attention: sliding, window: 1024, curve: hilbert, decode_layer: -2}
  # 500 instance + 100 semantic queries; each layer: self-attention per stream -> image
  # cross-attention -> 3D deformable cross-attention into the fused volume -> cross-attention to
  # the coarse Gaussians ("keypoints") -> cross-attention to the other stream -> FFN; a 10-d box
  # head on the instance queries drives their reference points (layer to layer, and frame to frame
  # for tracked queries); the sigmoid class head starts at probability 0.01 (ours: the usual
  # focal-loss prior)
  decoder: {instance_queries: 500, semantic_queries: 100, streams: separate, keypoint_attention: true,
            box_head: true, class_prior: 0.01}
  # sigmoid class scores, class threshold 0.2, argmax over queries of class * mask, occupancy 0.5;
  # overlap filter: ours 0.8 (Mask2Former's panoptic default)
  panoptic: {class_activation: sigmoid, score_threshold: 0.2, mask_threshold: 0.5, overlap_threshold: 0.8}
  # new track above 0.4, recorded (seen) above 0.4, written out above 0.2, ended after 7 unseen frames
  tracker: {new_score: 0.4, record_score: 0.4, output_score: 0.2, max_missed: 7}
  loss:
    # instance queries: focal class 2, mask BCE 100 with positives x8, Dice 5, box L1 0.25
    class_loss: focal
    class_weight: 2.0
    mask_weight: 100.0
    mask_pos_weight: 8.0
    dice_weight: 5.0
    box_weight: 0.25
    # semantic queries: focal class 2, BCE 5, Dice 5
    semantic: {class_weight: 2.0, mask_weight: 5.0, dice_weight: 5.0}
    # dense voxel CE 10: the splatted Gaussians' per-voxel class loss (gaussian_semantic_weight)
    gaussian_semantic_weight: 10.0
    # matching per decoder layer, costs focal 2 / mask CE 1 / Dice 1 / box 0.25, on camera-visible voxels
    matcher: {class: 2.0, mask: 1.0, dice: 1.0, box: 0.25, class_cost: focal, per_layer: true}
    use_camera_mask: true
