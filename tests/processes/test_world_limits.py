"""The world's plant applies a command inside the vehicles' limits, whatever the command says (a bug,
or a forgery that passed validation: issue 14's 999 m/s burst)."""

from __future__ import annotations

from process_helpers import CONFIGS

from swarm.proc.common import Lifecycle, load
from swarm.proc.world import WorldProcess
from swarm.transport.codec import encode
from swarm.transport.messages import Command


def test_the_world_clamps_commands_to_the_vehicle_limits_and_counts_them():
    loaded = load(str(CONFIGS / "sim1_natural_tracking.toml"))
    world = WorldProcess(loaded, bus=None, life=Lifecycle())  # the bus is only used once it runs
    iv = loaded.setup.params.intervals
    key = world.keys.cmd(2)
    world.on_cmd(key, encode(Command(agent=2, seq=0, t_s=0.0, step=0, v_m_s=999.0, omega_rad_s=-999.0, holding=False)))
    world.on_cmd(world.keys.cmd(3), encode(Command(agent=3, seq=0, t_s=0.0, step=0, v_m_s=0.5, omega_rad_s=0.1, holding=False)))
    world.apply_commands(lambda k: k in (2, 3))
    assert (world.v[1], world.om[1]) == (iv.v_hi, iv.omega_lo)
    assert (world.v[2], world.om[2]) == (0.5, 0.1)
    assert world.counters["cmd_clamped"] == 1
