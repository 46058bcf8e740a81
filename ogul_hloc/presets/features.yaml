# Local-feature presets (extract_features.confs): output store name, extractor model conf
# (ogul_hloc/extractors/NAME.py), image preprocessing. `base: NAME` inherits another preset.
sift:
  output: feats-sift
  model: {name: sift, max_num_features: 4096}
  preprocessing: {grayscale: true, resize_max: 1600}
sift-8k:
  base: sift
  output: feats-sift-8k
  model: {max_num_features: 8192}
aliked-n16:
  output: feats-aliked-n16
  model: {name: aliked, model_name: aliked-n16, max_num_keypoints: 4096}
  preprocessing: {grayscale: false, resize_max: 1024}
aliked-t16:
  base: aliked-n16
  output: feats-aliked-t16
  model: {model_name: aliked-t16}
aliked-n32:
  base: aliked-n16
  output: feats-aliked-n32
  model: {model_name: aliked-n32}
