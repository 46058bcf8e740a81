"""WxBS F-recall, methods side by side (same as `ogul benchmark wxbs`).

python benchmarks/bench_wxbs.py --root ../shared/data/wxbs --out outputs/wxbs.json
"""

from ogul_hloc.benchmarks.wxbs import cli

if __name__ == "__main__":
    cli()
