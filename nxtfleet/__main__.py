"""``python -m nxtfleet``: the ``nxtfleet`` command line."""

import sys

from .orchestrator.cli import main

sys.exit(main())
