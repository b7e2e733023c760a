"""The contract between a bridge and everything that talks to it (DESIGN.md: a contract).

- ``keys``: every Zenoh key, built and parsed in one place;
- ``mailbox``: the mailbox channel, both halves (the bridge's publisher, the relays'
  and choreographies' subscriber) and its attachment;
- ``payloads``: the JSON shapes published and exchanged besides the command table's.

The bridge service and the orchestrator both import it; it imports only the protocol.
"""
