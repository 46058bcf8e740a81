# Your own photos with OGuL: the sift+ogul preset with 8192 SIFT keypoints per image (photos
# are larger than the benchmark images). Run it with
#   ogul run --conf confs/my-photos.yaml --images DB_DIR --queries Q_DIR --outputs OUT
base: sift+ogul            # a pipeline preset of ogul_hloc/presets/pipelines.yaml
features: sift-8k          # a features preset of ogul_hloc/presets/features.yaml
objects: windownet-aliked  # learned windows, ALIKED GeM box descriptors (--weights-dir)
