"""Zenoh sessions, key expressions and msgspec messages.

| module       | what                                                                        |
|--------------|-----------------------------------------------------------------------------|
| ``keys``     | the key-expression scheme ``swarm/<name>/…``, spatial cells, key parsing    |
| ``messages`` | versioned msgspec Structs of every wire message                             |
| ``codec``    | encode; decode + validate with reject reasons; sequence tracking            |
| ``session``  | Zenoh configs in one place, sessions, and :class:`Bus` (Zenoh → asyncio)    |

The wire format is specified in ``docs/protocol.md``.
"""
