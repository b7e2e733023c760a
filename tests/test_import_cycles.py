"""No module of the orchestrator imports itself through others, not even for type checking
alone (grimp reads the import graph; lint-imports keeps the bridge's, type-only imports
aside)."""

from __future__ import annotations

import grimp


def test_no_import_cycles_in_the_orchestrator() -> None:
    graph = grimp.build_graph("nxtfleet", include_external_packages=False)
    ours = {m for m in graph.modules if m.startswith(("nxtfleet.orchestrator", "nxtfleet.cli"))}
    assert {"nxtfleet.cli", "nxtfleet.orchestrator.fleet", "nxtfleet.orchestrator.moves",
            "nxtfleet.orchestrator.cli.up", "nxtfleet.orchestrator.lab.acl",
            "nxtfleet.orchestrator.config.moves"} <= ours
    cycles = set()
    for module in ours:
        for imported in graph.find_modules_directly_imported_by(module) & ours:
            back = graph.find_shortest_chain(importer=imported, imported=module)
            if back:
                cycles.add(" -> ".join((module, *back)))
    assert not cycles, "\n".join(sorted(cycles))
