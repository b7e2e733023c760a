"""The fleet's tools, one module each (the table of every tool is nxtfleet/cli.py): each has
``configure(parser)`` and ``run(args)``; options.py holds the arguments they share and
reach.py how those that talk to a running fleet reach it."""

from nxtfleet.cli import main  # the console script of an install made before nxtfleet/cli.py

__all__ = ["main"]
