"""The JSON Schema of a fleet file, from the models, so editors complete and check it.

``python -m nxtfleet.orchestrator.config.schema`` prints it; ``--write`` refreshes the
shipped ``fleet.schema.json`` beside this module (a test keeps it equal to the models).
With the YAML language server (VS Code's YAML extension, and others) a fleet file names it
in its first line: ``# yaml-language-server: $schema=PATH-OR-URL``.

Each field type says what it adds (fields.py: ``pattern``, ``enum``, ``minimum``), and a
model whose YAML form is not its fields describes that form (``Model.file_schema``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from pydantic.json_schema import GenerateJsonSchema

from .fleet import FleetConfig

SHIPPED = Path(__file__).with_name("fleet.schema.json")


class _FileSchema(GenerateJsonSchema):
    def field_title_should_be_set(self, schema: Any) -> bool:
        return False  # a field's title would only repeat its key


def fleet_schema() -> dict[str, Any]:
    schema = FleetConfig.model_json_schema(by_alias=True, mode="validation",
                                           schema_generator=_FileSchema)
    head = {"$schema": _FileSchema.schema_dialect, "title": "nxtfleet fleet file",
            "description": "A fleet of NXT bricks: its bricks, how the orchestrator joins "
                           "Zenoh, mailbox relays, telemetry and an optional choreography "
                           "(nxtfleet's README, 'fleet.yaml')."}
    return _plain({**head, **{k: v for k, v in schema.items() if k not in head}})


def _plain(schema: Any) -> Any:
    """Descriptions (from docstrings) as an editor shows them: one line, `code`."""
    if isinstance(schema, dict):
        return {k: " ".join(v.replace("``", "`").split())
                if k == "description" and isinstance(v, str) else _plain(v)
                for k, v in schema.items()}
    return [_plain(v) for v in schema] if isinstance(schema, list) else schema


def schema_text() -> str:
    """The schema as the shipped file holds it."""
    return json.dumps(fleet_schema(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m nxtfleet.orchestrator.config.schema",
        description="Print the JSON Schema of fleet.yaml (or write the shipped copy).")
    parser.add_argument("--write", action="store_true", help=f"write it to {SHIPPED.name} "
                                                              "in the package")
    args = parser.parse_args(argv)
    if args.write:
        SHIPPED.write_text(schema_text(), encoding="utf-8")
    else:
        sys.stdout.write(schema_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
