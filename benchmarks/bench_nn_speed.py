"""Our NN matcher against kornia's match_smnn at 2k/4k/8k features, as ratios in one run.

python benchmarks/bench_nn_speed.py [--sizes 2048,4096,8192]
"""

from ogul_hloc.benchmarks.nn_speed import cli

if __name__ == "__main__":
    cli()
