"""nxtfleet's orchestrator: everything about many bricks."""
