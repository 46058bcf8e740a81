"""Window detectors (learned vs learning-free): AP50 / recall50, day and night, time per image.

    python benchmarks/bench_detection.py --images ../shared/data/labelmefacade/images \
        --labels ../shared/data/labelmefacade/labels \
        --names ogul_hloc/detection/splits/labelmefacade_split.json --out outputs/det_val.json
"""

from ogul_hloc.benchmarks.detection import main

if __name__ == "__main__":
    main()
