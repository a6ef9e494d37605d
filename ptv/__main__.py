"""``python -m heapseg.ptv`` -- same as the console script."""

import sys

from heapseg.ptv.cli import main

__all__ = []

sys.exit(main())
