"""The asyncio runtime of one agent (``swarm agent``): neighbour table and tick loop.

| module       | what                                                                         |
|--------------|------------------------------------------------------------------------------|
| ``table``    | :class:`NeighbourTable`: range filter with hysteresis, staleness, per-step data |
| ``runtime``  | :class:`AgentProcess`: subscriptions, lockstep/realtime ticks, publishing     |
"""
