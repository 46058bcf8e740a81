# The sift+ogul preset with extraction, detection and matching on 4 Ray workers of the running
# cluster (pip install 'ogul-hloc[ray]'; `ray start --head` first). Run it with
#   ogul run --conf confs/ray.yaml --dataset DATASET --outputs OUT
base: sift+ogul
workers: 4
ray_address: auto          # null: a local Ray started for the run
ray:                       # more options of ogul_hloc.parallel.RayOptions
  chunk_size: 16
