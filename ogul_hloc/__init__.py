"""ogul-hloc: Object-Guided Localization as a plug-in matcher for hloc-style pipelines."""

# Import order, native: load the system zlib and Pillow's image core before anything can load
# pycolmap. pycolmap 4.2.1's _core extension exports its own copy of zlib's symbols (deflate,
# crc32, zlibVersion, ...); a system libz.so.1 loaded after it binds some of its internal calls
# to those copies, and the first compression then corrupts the heap and aborts the process
# (SIGABRT in ImagingZipEncode, exit 134). Reproduction, outside this package:
#     import pycolmap
#     from PIL import Image
#     import numpy as np
#     Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save("x.png")  # aborts
# Every module of this package, and so every Ray worker that unpickles one of its functions,
# runs this file first, so they all get the safe order.
import logging
import zlib  # noqa: F401  (the system libz, before pycolmap)

import PIL._imaging  # noqa: F401  (Pillow's core and its libz, before pycolmap)

__version__ = "0.1.0"

logger = logging.getLogger("ogul_hloc")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(
        logging.Formatter("[%(asctime)s %(name)s %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S")
    )
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
