"""``python -m strapnav``: the same command line as ``strapnav``."""

import sys

from .cli import main

sys.exit(main())
