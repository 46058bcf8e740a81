"""`python -m ogul_hloc.synth OUT_DIR [--tiny] [--seed N]`: generate the synthetic city."""

import argparse
import time

import cv2

from .. import logger
from .city import default_conf, generate_city, tiny_conf


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out_dir")
    parser.add_argument("--tiny", action="store_true", help="small city for quick tests")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads")
    args = parser.parse_args(argv)
    cv2.setNumThreads(args.threads)
    conf = {**(tiny_conf if args.tiny else default_conf), "seed": args.seed}
    t0, c0 = time.time(), time.process_time()
    generate_city(args.out_dir, conf)
    logger.info("wall %.1f s, cpu %.1f s", time.time() - t0, time.process_time() - c0)


if __name__ == "__main__":
    main()
