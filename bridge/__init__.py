"""Everything that touches one brick (DESIGN.md; the layers: docs/ARCHITECTURE.md).

The simulator is a link backend like any from outside the link package: importing it
registers its ``sim:`` scheme and pyusb backend (sim/__init__.py) without loading it.
"""

from . import sim as _sim  # noqa: F401
