"""A child process for the transport tests: a real Zenoh client of the test's router.

    child_bus.py token   PORT SWARM K             declare alive/agent/K, say "ready", wait for stdin EOF
    child_bus.py publish PORT SWARM K COUNT RATE  wait for a subscriber, say "ready", publish COUNT
                                                  AgentStates at RATE per second (t_s = monotonic
                                                  clock, shared by processes on Linux), say "done",
                                                  wait for stdin EOF

Every wait has a deadline; the process also ends when its parent closes stdin (or kills it).
"""

from __future__ import annotations

import sys
import time

from swarm.transport.keys import SwarmKeys
from swarm.transport.session import Bus, client_config


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def main(argv: list[str]) -> int:
    mode, port, swarm, k = argv[0], int(argv[1]), argv[2], int(argv[3])
    keys = SwarmKeys(swarm)
    with Bus(client_config(port)) as bus:
        if mode == "token":
            bus.declare_token(keys.alive(k))
            _say("ready")
            sys.stdin.read()  # until the parent closes stdin or kills us
            return 0
        if mode == "publish":
            from transport_helpers import agent_state

            count, rate = int(argv[4]), float(argv[5])
            key = keys.state(k)
            deadline = time.monotonic() + 10.0
            while not bus.matching(key):
                if time.monotonic() > deadline:
                    _say("error: no subscriber matched within 10 s")
                    return 1
                time.sleep(0.001)
            _say("ready")
            start = time.monotonic()
            for seq in range(count):
                slot = start + seq / rate  # pacing, not synchronisation
                pause = slot - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                bus.publish(key, agent_state(sender=k, seq=seq, t_s=time.monotonic()))
            _say(f"done {count} in {time.monotonic() - start:.3f} s")
            sys.stdin.read()  # closing now could drop puts still queued; the parent says when
            return 0
    _say(f"error: unknown mode {mode!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
