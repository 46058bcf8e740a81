"""Synthetic-city localization, methods and ablations side by side, with stage times.

python benchmarks/bench_city.py --out outputs/city [--methods sift+nn-mutual,sift+ogul,...]
"""

import sys

from ogul_hloc.cli import main

if __name__ == "__main__":
    sys.exit(main(["demo", *sys.argv[1:]]))
