"""No module of nxtfleet imports itself through others (grimp reads the import graph).

grimp sees regular packages only: bridge/sim, a namespace package (no __init__.py), is
not in the graph."""

from __future__ import annotations

import grimp


def test_no_import_cycles() -> None:
    graph = grimp.build_graph("nxtfleet", include_external_packages=False)
    cycles = set()
    for module in graph.modules:
        for imported in graph.find_modules_directly_imported_by(module):
            back = graph.find_shortest_chain(importer=imported, imported=module)
            if back:
                cycles.add(" -> ".join((module, *back)))
    assert {"nxtfleet.cli", "nxtfleet.orchestrator.fleet", "nxtfleet.orchestrator.moves",
            "nxtfleet.orchestrator.cli.up", "nxtfleet.orchestrator.lab.acl",
            "nxtfleet.bridge.service"} <= graph.modules
    assert not cycles, "\n".join(sorted(cycles))
