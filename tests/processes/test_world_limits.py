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


def test_in_real_time_a_vehicle_follows_only_a_fresh_command_of_a_live_agent():
    """The real-time physics step (WorldProcess.apply_realtime): agent 2 live with a fresh command follows
    it (clamped); agent 3's command is older than the timeout, agent 4 lost its liveliness: both hold."""
    loaded = load(str(CONFIGS / "sim1_natural_tracking.toml"))
    world = WorldProcess(loaded, bus=None, life=Lifecycle())
    iv = loaded.setup.params.intervals
    for k in range(1, 6):
        world.on_alive(world.keys.alive(k), True)
    world.on_alive(world.keys.alive(4), False)
    for k, at in ((2, 10.0), (3, 10.0 - world.cmd_timeout_s - 0.01), (4, 10.0)):
        world.on_cmd(world.keys.cmd(k), encode(Command(agent=k, seq=0, t_s=0.0, step=-1, v_m_s=999.0, omega_rad_s=0.2, holding=False)),
                     arrived_s=at)
    world.apply_realtime(10.0)
    assert (world.v[1], world.om[1]) == (iv.v_hi, 0.2)
    assert world.v[2] == world.om[2] == world.v[3] == world.om[3] == 0.0
    assert world.v[0] == world.v[4] == 0.0  # no command at all
    assert world.counters["held_vehicles"] == 4 and world.counters["cmd_clamped"] == 3
