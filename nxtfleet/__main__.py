"""``python -m nxtfleet``: the ``nxtfleet`` command line."""

import sys

from .cli import main

sys.exit(main())
