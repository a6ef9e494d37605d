"""``python -m heapseg.imaging`` -- same as the console script."""

import sys

from .cli import main

sys.exit(main())
