"""Geometry benchmark (issue 3): VP accuracy, plane columns, box IoU, rectification, speed.

The implementation lives in :mod:`ogul_hloc.geometry.benchmark`; run

    python benchmarks/bench_geometry.py --out outputs/bench_geometry [--city DIR] [--quick]
"""

from ogul_hloc.geometry.benchmark import main

if __name__ == "__main__":
    main()
