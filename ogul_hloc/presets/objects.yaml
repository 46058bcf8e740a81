# Object-store presets (detect_objects.confs): window detector, box geometry (sources: which
# derivations to fuse, O OA R RA; fusion_iou: quad-IoU NMS threshold; rectified_scales:
# detector scales on the rectified planes, null: the detector's), box descriptor.
# `base: NAME` inherits another preset; &geometry / *geometry is a YAML anchor (one block).

# Default: learned detector, both derivations adjusted to the VPs ((O + R)·A, table 2), ALIKED
# dense map + GeM (table 4's "D2-Net + GeM" role, with weights that are available here).
windownet-aliked:
  output: objects-windownet-aliked
  detector: {name: windownet, scales: [1.0, 2.0]}
  geometry: &geometry
    sources: [OA, RA]
    fusion_iou: 0.5
    max_boxes: 500
    min_area: 16.0
    rectified_scales: null
  descriptor:
    backbone: aliked
    weights: null  # null: $OGUL_WEIGHTS_DIR/aliked/aliked-n16.pth, else downloaded by kornia
    model_name: aliked-n16
    pooling: gem
    p: 3.0
    grid: 16
    resize_max: 512
# weight-free box descriptors (pixels): the demo's object preset
windownet-raw:
  output: objects-windownet-raw
  detector: {name: windownet, scales: [1.0, 2.0]}
  geometry: *geometry
  descriptor: {backbone: raw, pooling: gem, p: 3.0, grid: 16, resize_max: 640}
windownet-d2net:
  output: objects-windownet-d2net
  detector: {name: windownet, scales: [1.0, 2.0]}
  geometry: *geometry
  descriptor:
    backbone: d2net
    weights: null  # null: $OGUL_D2NET_WEIGHTS or ogul_hloc/weights/d2_tf.pth (user-supplied)
    pooling: gem
    p: 3.0
    grid: 16
    resize_max: 640
windownet-aliked-avg:
  output: objects-windownet-aliked-avg
  detector: {name: windownet, scales: [1.0, 2.0]}
  geometry: *geometry
  descriptor:
    {backbone: aliked, weights: null, model_name: aliked-n16, pooling: avg, grid: 16, resize_max: 512}
# MSER regions instead of the learned detector (no weights at all)
mser-raw:
  base: windownet-raw
  output: objects-mser-raw
  detector: {name: mser}
