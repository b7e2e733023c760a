"""No module of nxtfleet imports itself through others, not even for type checking alone
(grimp reads the import graph; lint-imports keeps the layers). Where one side only needs
the other's shape, it types against a protocol (the simulator's ``Host`` and the VM's
``Machine``; moves' ``FleetView``)."""

from __future__ import annotations

import grimp


def test_no_import_cycles() -> None:
    graph = grimp.build_graph("nxtfleet", include_external_packages=False)
    ours = set(graph.modules)
    assert {"nxtfleet.cli", "nxtfleet.orchestrator.fleet", "nxtfleet.orchestrator.moves",
            "nxtfleet.orchestrator.cli.up", "nxtfleet.orchestrator.lab.acl",
            "nxtfleet.orchestrator.config.moves", "nxtfleet.bridge.sim.brick",
            "nxtfleet.bridge.sim.runner", "nxtfleet.bridge.sim.vm.vm",
            "nxtfleet.bridge.sim.vm.interp"} <= ours
    cycles = set()
    for module in ours:
        for imported in graph.find_modules_directly_imported_by(module) & ours:
            back = graph.find_shortest_chain(importer=imported, imported=module)
            if back:
                cycles.add(" -> ".join((module, *back)))
    assert not cycles, "\n".join(sorted(cycles))
