"""The world's Sensing streams as a receiver counts them (swarm/proc/world.py): every addressed agent's
sensing (key ``agent/<k>/sensing``, the stream a receiver's SequenceTracker keeps) counts 0, 1, 2, ...
one per step, however many agents the world serves. One counter shared by all N streams made each
stream jump by N per step; beyond the tracker's bound (64 + 1000 Hz · Δt: 114 at 20 Hz) every
sensing was rejected as ``seq``: 400 agents in 4 hosts, 30 419 rejects in 25 s, no agent ticking."""

from __future__ import annotations

import math

import numpy as np

from swarm.proc.common import Lifecycle, load
from swarm.proc.world import WorldProcess
from swarm.transport.codec import Validator, encode
from swarm.transport.messages import Sensing


class ListBus:
    """Keeps every message published, in order (only what the world's publish_sensing calls)."""

    def __init__(self) -> None:
        self.out: list[tuple[str, object]] = []

    def publish(self, key: str, message: object) -> None:
        self.out.append((key, message))


def ring_config(path, n: int) -> str:
    """``n`` agents on a ring 2 m apart, a range graph: enough streams to exceed the tracker's bound."""
    R = 2.0 * n / (2 * math.pi)
    phis = [round(2 * math.pi * i / n, 5) for i in range(n)]
    pos = [[round(R * math.cos(p), 3), round(R * math.sin(p), 3)] for p in phis]
    path.write_text(f'''scenario = "ring{n}"
mode = "tracking"
duration_s = 10.0
dt_s = 0.05
seed = 1
[pattern]
d_star = {[round(R, 3)] * n}
phi_r = {phis}
phi_star = {phis}
[reference]
r0 = [0.0, 0.0]
psi0 = 0.0
v0 = "0.3"
omega0 = "0.0"
orientation = "natural"
G0_scale = "1"
[limits]
v_max_m_s = 2.0
omega_max_rad_s = 2.0
[graph]
kind = "range"
r_in_m = 5.0
r_out_m = 6.0
max_neighbours = 6
pinned = [1]
[initial]
positions = {pos}
headings = {[0.0] * n}
frames = "aligned"
''')
    return str(path)


def test_every_agents_sensing_counts_one_per_step_and_passes_its_receivers_tracker(tmp_path):
    n, steps, dt = 150, 6, 0.05
    bus = ListBus()
    world = WorldProcess(load(ring_config(tmp_path / "ring.toml", n)), bus, Lifecycle())
    now = [0.0]
    receivers = {k: Validator(world.keys, clock=lambda: now[0]) for k in range(1, n + 1)}  # one per agent, as each agent has
    for step in range(steps):
        bus.out.clear()
        world.publish_sensing(step * dt, step, dt, 0j, list(range(1, n + 1)))
        now[0] += dt  # a receiver on time at 20 Hz
        assert len(bus.out) == n
        for key, msg in bus.out:
            assert isinstance(msg, Sensing)
            assert msg.seq == step, (key, msg.seq, step)  # its own stream: one per step, whatever n is
            got = receivers[msg.agent](key, encode(msg))[1]  # raises MessageError("seq") on a jump beyond the bound
            assert got.seq == step
    assert all(sum(v.counter.values()) == 0 for v in receivers.values())
    assert np.all(np.array(world.sensing_seq[1:]) == steps)
