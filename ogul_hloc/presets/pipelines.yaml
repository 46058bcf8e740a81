# Pipeline presets: what `ogul run --conf NAME`, `pipeline.run(conf=NAME)`, the demo and the
# WxBS benchmark (`--methods`) take. Named FEATURES+MATCHER[-VARIANT]; `features`, `matcher`
# and `objects` name presets of features.yaml, matchers.yaml and objects.yaml, or are
# {preset: NAME, ...overrides}. "<objects>" stands for the caller's object preset
# (methods.method_conf(name, objects=...); `ogul run`: windownet-aliked). `base: NAME`
# inherits another pipeline preset (deep merge). Every preset is merged over `default`.

default:
  name: null
  features: sift
  matcher: NN-mutual
  objects: null
  weights_dir: null
  # query pairs: "poses" (from gt_poses.txt, or the dataset's pairs_query.txt) or "retrieval"
  # (vocabulary tree over the database's SIFT features; recall vs the pose-based pairs)
  pairs:
    db_num_matched: 8
    query_num_matched: 5
    rotation_threshold: 60.0
    query: poses
    retrieval_num: 10  # retrieved per query (its recall is reported)
    retrieval_num_matched: 10  # of which matched and localized against
  triangulation: {max_error: 4.0}
  # pose_consensus: the pose most retrieved images agree on (localize_sfm); null: on when
  # the query pairs are retrieved, off for pairs from the ground-truth poses; ransac_seed: PnP's
  # RANSAC random seed; ransac_states N > 1: each query localized again with seeds 1..N-1 on
  # the same matches and model (summary "ransac_states"; the state-0 keys stay those of seed 0)
  localization: {ransac_thresh: 12.0, pose_consensus: null, ransac_seed: 0, ransac_states: 1}
  night_key: night
  # show COLMAP's own log lines (pycolmap SIFT, triangulation, localization); off: quiet
  verbose: false
  # Ray: extract, detect and match on `workers` actors (0: this process alone) of the cluster
  # at `ray_address` (null: a local Ray started for the run; "auto": the running cluster);
  # `ray`: more options of ogul_hloc.parallel.RayOptions (gpus_per_worker, chunk_size, ...)
  workers: 0
  ray_address: null
  ray: {}

# Upright RootSIFT + mutual nearest neighbour (the paper's baseline)
sift+nn-mutual: {features: sift, matcher: NN-mutual}
# Upright RootSIFT + mutual NN with Lowe's ratio test (0.8)
sift+nn-ratio: {features: sift, matcher: NN-ratio}
sift+adalam: {features: sift, matcher: adalam}
# Upright RootSIFT + OGuL: objects (windows) guide the matching; drop-in for NN
sift+ogul: {features: sift, matcher: ogul, objects: "<objects>"}
aliked+nn-mutual: {features: aliked-n16, matcher: NN-mutual}
aliked+ogul: {features: aliked-n16, matcher: ogul-aliked, objects: "<objects>"}

# ablations (paper tables 2-4, and the additions beyond the paper)
# boxes of one source only (their own object store)
sift+ogul-O:
  base: sift+ogul
  objects: {preset: "<objects>", geometry: {sources: [O]}, output: "objects-<objects>-O"}
sift+ogul-OA:
  base: sift+ogul
  objects: {preset: "<objects>", geometry: {sources: [OA]}, output: "objects-<objects>-OA"}
sift+ogul-R:
  base: sift+ogul
  objects: {preset: "<objects>", geometry: {sources: [R]}, output: "objects-<objects>-R"}
sift+ogul-RA:
  base: sift+ogul
  objects: {preset: "<objects>", geometry: {sources: [RA]}, output: "objects-<objects>-RA"}
# matcher-conf overrides (same object store)
sift+ogul-VP:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-VP, model: {vp_constraint: true}}
sift+ogul-noadd:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-noadd, model: {additional_matches: false}}
sift+ogul-nocheck:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-nocheck, model: {nn_check: false}}
sift+ogul-refine:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-refine, model: {refine_guided: true}}
# without a homography: plain mutual NN (no ratio test), as before the fallback rule
sift+ogul-mutualfb:
  base: sift+ogul
  matcher:
    {preset: ogul, output: matches-ogul-mutualfb, model: {fallback_ratio_threshold: null}}
# the paper's order: no appearance check, guided matches first, NN only on the rest
sift+ogul-paper:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-paper
    model: {nn_check: false, keep_confident_nn: false}
# safety rules (issue 24): no verified homography -> exactly NN-ratio (s1); and only verified
# homographies add matches, the other added matches pass NN-ratio's ratio test (s2)
sift+ogul-s1:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-s1
    model: {nn_below_evidence: true, fallback_ratio_threshold: 0.8}
sift+ogul-s2:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-s2
    model:
      unverified: drop
      fallback_ratio_threshold: 0.8
      nn: &nn-ratio {ratio_threshold: 0.8, distance_threshold: null, do_mutual_check: true}
# no verified homography -> exactly the fallback NN (mutual, ratio 0.95)
sift+ogul-s4:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-s4, model: {nn_below_evidence: true}}
# an unverified homography adds matches only at evidence z >= 2 (verified: 2.5); a pair
# with none left: exactly the fallback NN
sift+ogul-s5:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-s5, model: {evidence_level: 2.0}}
sift+ogul-s3:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-s3
    model: {unverified: drop, fallback_ratio_threshold: 0.8}
# issue 24, session 2026-12-23b (measured, not kept): guided matches kept within 1.5 px of a
# homography refitted on them (ogul.safety.refit_guided); refit: whatever the refit's support,
# refit50: only where at least half lie within 1.5 px of it; mfb: the mutual NN fallback,
# f98: fallback ratio 0.98
sift+ogul-refit:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-refit
    model: {guided_refit_px: 1.5, refit_min_fraction: 0.0}
sift+ogul-refit-mfb:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-refit-mfb
    model: {guided_refit_px: 1.5, fallback_ratio_threshold: null, refit_min_fraction: 0.0}
sift+ogul-refit-f98:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-refit-f98
    model: {guided_refit_px: 1.5, fallback_ratio_threshold: 0.98, refit_min_fraction: 0.0}
sift+ogul-refit50:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-refit50
    model: {guided_refit_px: 1.5, refit_min_fraction: 0.5}
sift+ogul-refit50-mfb:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-refit50-mfb
    model: {guided_refit_px: 1.5, fallback_ratio_threshold: null, refit_min_fraction: 0.5}
# issue 24, session 2026-12-23c: the epipolar-checked fallback (ogul.epipolar) of a pair
# without a kept homography: every NN-ratio match plus the mutual NN matches within 2 px of an
# F fitted to the NN-ratio ones, where it has 20 inliers among them (efb) or 12 (efb12), else
# the 0.95 fallback (-m: else mutual NN); -p15 / -p3: at 1.5 / 3 px; -a: also on a pair with
# homographies, additional NN matches kept only within 2 px of an F fitted to the kept NN and
# verified guided matches
sift+ogul-efb:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb
    model:
      {fallback_epipolar_px: 2.0, fallback_epipolar_min_inliers: 20, fallback_epipolar_union: false, fallback_epipolar_else_mutual: false}
sift+ogul-efb12:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12
    model:
      {fallback_epipolar_px: 2.0, fallback_epipolar_min_inliers: 12, fallback_epipolar_union: false, fallback_epipolar_else_mutual: false}
sift+ogul-efb12-m:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-m
    model:
      {fallback_epipolar_px: 2.0, fallback_epipolar_min_inliers: 12, fallback_ratio_threshold: null, fallback_epipolar_union: false, fallback_epipolar_else_mutual: false}
sift+ogul-efb12-p15:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-p15
    model:
      {fallback_epipolar_px: 1.5, fallback_epipolar_min_inliers: 12, fallback_epipolar_union: false, fallback_epipolar_else_mutual: false}
sift+ogul-efb12-p3:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-p3
    model:
      {fallback_epipolar_px: 3.0, fallback_epipolar_min_inliers: 12, fallback_epipolar_union: false, fallback_epipolar_else_mutual: false}
sift+ogul-efb12-a:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-a
    model:
      {fallback_epipolar_px: 2.0, fallback_epipolar_min_inliers: 12, additional_epipolar_px: 2.0, fallback_epipolar_union: false, fallback_epipolar_else_mutual: false}
# -u: the 0.95 fallback's matches plus the F-consistent mutual NN ones (fallback_epipolar_union)
sift+ogul-efb-u:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb-u
    model:
      {fallback_epipolar_px: 2.0, fallback_epipolar_min_inliers: 20, fallback_epipolar_union: true, fallback_epipolar_else_mutual: false}
sift+ogul-efb12-u:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-u
    model:
      {fallback_epipolar_px: 2.0, fallback_epipolar_min_inliers: 12, fallback_epipolar_union: true, fallback_epipolar_else_mutual: false}
sift+ogul-efb12-p3-u:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-p3-u
    model:
      {fallback_epipolar_px: 3.0, fallback_epipolar_min_inliers: 12, fallback_epipolar_union: true, fallback_epipolar_else_mutual: false}
# -um: -u, and a pair whose F has too few inliers gets mutual NN (fallback_epipolar_else_mutual);
# OGuL's default since 2026-12-24 (the preset stays, for the tables that name it)
sift+ogul-efb12-p3-um:
  base: sift+ogul
  matcher:
    preset: ogul
    output: matches-ogul-efb12-p3-um
    model:
      fallback_epipolar_px: 3.0
      fallback_epipolar_min_inliers: 12
      fallback_epipolar_union: true
      fallback_epipolar_else_mutual: true
# the default before 2026-12-24: a pair without a kept homography gets the NN matches of the
# 0.95 ratio test alone (no epipolar fallback)
sift+ogul-fb95:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-fb95, model: {fallback_epipolar_px: null}}
# issue 24, session 2026-12-24 (SIFT day/0011, measured): guided matches of an ECC-refined
# homography searched within 2 px (rr2) or 1.5 px (rr15) of its projections instead of 5: on
# the city its near misses (an undetected partner replaced by a keypoint 1-4 px away) go
sift+ogul-rr2:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-rr2, model: {r_search_refined: 2.0}}
sift+ogul-rr15:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-rr15, model: {r_search_refined: 1.5}}
# issue 24, session 2026-12-24 (grown support): an ECC-refined homography's support grows by
# 0.25 (g25) or 0 (g0) x sqrt(hull area) instead of 0.5: on the city most keypoints a refined
# homography guides lie off its plane (median GT error 37 px)
sift+ogul-g25:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-g25, model: {grow_refined: 0.25}}
sift+ogul-g0:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-g0, model: {grow_refined: 0.0}}
aliked+ogul-refit:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-refit
    model: {guided_refit_px: 1.5, refit_min_fraction: 0.5}
# the ALIKED veto against every mutual NN match in a support, not only the ratio-0.8 ones, is
# ogul-aliked's default since 2026-12-24 (min 30 matches; mcheck: 12); rcheck: the veto on the
# ratio-0.8 NN matches (min 12), the ogul-aliked conf before that
aliked+ogul-rcheck:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-rcheck
    model: {nn_check_ratio: 0.8, nn_check_min_matches: 12}
aliked+ogul-mcheck:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-mcheck
    model: {nn_check_ratio: null, nn_check_min_matches: 12}
# issue 24, session 2026-12-24g: a homography of only 2 box pairs (min_support) is verified at
# z >= 3.6 since then (zm36, the default; the homography set's keep misses had z 3.0-4.2);
# zmoff: at 2.5 like the others (the default before), zm45: at 4.5
sift+ogul-zmoff:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-zmoff, model: {verify_min_score_minimal: null}}
sift+ogul-zm45:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-zm45, model: {verify_min_score_minimal: 4.5}}
aliked+ogul-zmoff:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-zmoff
    model: {verify_min_score_minimal: null}
# issue 24, session 2026-12-25d: the mutual guided check (guided_mutual), the SIFT default
# since then; gmoff: one-way guided search (the default before); aliked+ogul-gm: the check
# for ALIKED, measured and not kept
sift+ogul-gmoff:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-gmoff, model: {guided_mutual: false}}
aliked+ogul-gm:
  base: aliked+ogul
  matcher: {preset: ogul-aliked, output: matches-ogul-aliked-gm, model: {guided_mutual: true}}
# issue 24/25, session 2026-12-24h: the appearance veto inside box matching (vg): a vetoed
# homography frees its boxes, so a right one that shared them (a tie on a window grid) can win
# the next round
sift+ogul-vg:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-vg, model: {veto_in_greedy: true}}
aliked+ogul-vg:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-vg
    model: {veto_in_greedy: true}
# the same session: support (then anchors) ranks each round's candidates, and the verification
# evidence breaks their ties (rt) instead of the summed IoU
sift+ogul-rt:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-rt, model: {rank_by_evidence: ties}}
aliked+ogul-rt:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-rt
    model: {rank_by_evidence: ties}
# the same session: with a kept homography, no NN matches among the features left unmatched
# after the kept NN and guided ones (nrem; on the city 1 % of those are right)
sift+ogul-nrem:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-nrem, model: {remaining_nn: false}}
aliked+ogul-nrem:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-nrem
    model: {remaining_nn: false}
aliked+ogul-s2:
  base: aliked+ogul
  matcher: {preset: ogul-aliked, output: matches-ogul-aliked-s2, model: {nn: *nn-ratio}}
# box detectors and descriptors (a fixed object preset each)
sift+ogul-mser: {base: sift+ogul, objects: mser-raw}
sift+ogul-rawdesc: {base: sift+ogul, objects: windownet-raw}
sift+ogul-aliked-desc: {base: sift+ogul, objects: windownet-aliked}
sift+ogul-avgpool: {base: sift+ogul, objects: windownet-aliked-avg}
# issue 27, session 2026-12-24b: refinement by OpenCV's forward-additive ECC (the aligner before
# ogul.refine.ecc_align, which is inverse compositional), to measure the two side by side
sift+ogul-cvecc:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-cvecc, model: {refine: opencv-ecc}}
aliked+ogul-cvecc:
  base: aliked+ogul
  matcher: {preset: ogul-aliked, output: matches-ogul-aliked-cvecc, model: {refine: opencv-ecc}}
sift+ogul-rho:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-rho, model: {refined_radius_rho: [0.25, 0.5]}}
aliked+ogul-rho:
  base: aliked+ogul
  matcher:
    preset: ogul-aliked
    output: matches-ogul-aliked-rho
    model: {refined_radius_rho: [0.25, 0.5]}
sift+ogul-ka:
  base: sift+ogul
  matcher: {preset: ogul, output: matches-ogul-ka, model: {keep_mutual_nn_above: 0.25}}
