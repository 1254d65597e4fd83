"""The process swarm: world (embedded plant), reference (agent 0), launcher/recorder (``swarm run``).

| module        | process / role                                                              |
|---------------|-----------------------------------------------------------------------------|
| ``common``    | what every process shares: scenario loading, clocks, lifecycle, rows ↔ wire  |
| ``world``     | ``swarm world``: unicycles, sensing in each agent's frame, poses, lockstep clock |
| ``reference`` | ``swarm reference``: agent 0's signals, online reshapes                      |
| ``launcher``  | ``swarm run``: router, children, recorder, run directory                     |

The agent process itself is :mod:`swarm.agent.runtime`. Protocol and failure handling: ``docs/runtime.md``.
"""
