"""``python -m heapseg.synthetic`` -- same as the console script."""

import sys

from .cli import main

sys.exit(main())
