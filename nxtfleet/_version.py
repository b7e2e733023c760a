"""The version, in a module of its own: a bridge reads it without the package's lazy
``Fleet`` (nxtfleet/__init__.py), which would tie the bridge to the orchestrator."""

__version__ = "0.1.0"
