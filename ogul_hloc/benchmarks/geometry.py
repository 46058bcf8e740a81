"""`ogul benchmark geometry`: vanishing points, plane segmentation, box adjustment, speed."""

from ..geometry.benchmark import main

cli = main
