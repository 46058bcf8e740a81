"""OGuL versus NN time per pair at 2k/4k/8k keypoints and 10/50/200 boxes, as ratios.

python benchmarks/bench_ogul_speed.py [--keypoints 2048,4096,8192] [--boxes 10,50,200]
"""

from ogul_hloc.benchmarks.speed import cli

if __name__ == "__main__":
    cli()
