# Matcher presets (match_features.confs): output store name and matcher model conf
# (ogul_hloc/matchers/NAME.py). `base: NAME` inherits another preset.
NN-mutual:
  output: matches-NN-mutual
  model: {name: nearest_neighbor, do_mutual_check: true}
NN-ratio:
  base: NN-mutual
  output: matches-NN-mutual-ratio.8
  model: {ratio_threshold: 0.8}
NN-superpoint:
  base: NN-mutual
  output: matches-NN-mutual-dist.7
  model: {distance_threshold: 0.7}
adalam:
  output: matches-adalam
  model: {name: adalam}
ogul:
  output: matches-ogul
  model: {name: ogul}
# learned descriptors (ALIKED): mutual NN matches are kept, guided matches of verified
# homographies fill in (an unverified one adds nothing); without a homography: mutual NN.
# The veto reads every mutual NN match (learned ones are mostly right by day, and few pass a
# ratio test): a homography is dropped where 30 or more lie in its support and fewer than
# 0.3 of them agree with it (a facade period off, say)
ogul-aliked:
  base: ogul
  output: matches-ogul-aliked
  # its fallback is every mutual NN match already: no epipolar fallback to add to it; its
  # guided matches only fill in beside the mutual NN ones, and the mutual guided check wins
  # as many pairs and queries as it loses there, so ALIKED keeps the one-way search
  model:
    keep_mutual_nn: true
    guided_mutual: false
    unverified: drop
    fallback_ratio_threshold: null
    fallback_epipolar_px: null
    nn_check_ratio: null
    nn_check_min_matches: 30
