"""ogul-hloc: Object-Guided Localization as a plug-in matcher for hloc-style pipelines."""

import logging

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
