"""The NXT programs nxtfleet ships: NXC sources and the .rxe files nbc compiles from them.

The simulated brick's default flash holds the .rxe files (bridge/sim/programs.py reads
them with importlib.resources). Rebuild after editing a source:
``python -m nxtfleet.bridge.sim.vm.nbc programs``; ``--check`` compares instead.
"""
