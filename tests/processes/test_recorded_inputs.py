"""What a real-time record says a vehicle did when the recorder stops hearing its agent (issue 16's
partition): not the last command heard, but what the world plant applied once that command timed out."""

from __future__ import annotations

from pathlib import Path

from swarm.proc.common import CMD_TIMEOUT_S, load
from swarm.proc.launcher import Recorder
from swarm.transport.codec import encode
from swarm.transport.keys import SwarmKeys
from swarm.transport.messages import Command, Pose, Status

SIM1 = str(Path(__file__).resolve().parents[2] / "configs" / "sim1_natural_tracking.toml")


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_a_vehicle_whose_commands_stop_is_recorded_holding_not_moving_on() -> None:
    keys = SwarmKeys("rec")
    rec = Recorder(load(SIM1), keys, "realtime")
    rec.clock_s = clock = Clock()
    seq = 0

    def round_(t_s: float, v_world: dict[int, float]) -> None:
        nonlocal seq
        seq += 1
        for k in range(1, 6):
            rec.on_pose(keys.pose(k), encode(Pose(agent=k, seq=seq, t_s=t_s, step=-1, r_world_m=(float(k), 0.0),
                                                  psi_world_rad=0.0, v_m_s=v_world[k], omega_rad_s=0.0)))

    def commands(t_s: float, agents: range) -> None:
        for k in agents:
            rec.on_cmd(keys.cmd(k), encode(Command(agent=k, seq=seq + 1, t_s=t_s, step=-1, v_m_s=0.4, omega_rad_s=0.1)))

    commands(0.0, range(1, 6))
    round_(0.0, dict.fromkeys(range(1, 6), 0.4))
    for i in range(1, 21):  # 2 s: agents 1 and 2 cut off after 0.5 s (their commands no longer heard)
        clock.now += 0.1
        commands(0.1 * i, range(1, 6) if i <= 5 else range(3, 6))
        held = 0.1 * (i - 5) > CMD_TIMEOUT_S  # the world holds a vehicle whose command is older than the timeout
        round_(0.1 * i, {k: 0.0 if k <= 2 and held else 0.4 for k in range(1, 6)})
        inputs = rec.cmds[seq]  # what the record keeps as this round's inputs (v, ω, holding) per agent
        for k in (1, 2):
            if 0.1 * (i - 5) > CMD_TIMEOUT_S + 1e-9:  # their last command heard is stale: what the world applied
                assert inputs[k] == (0.0, 0.0, True), (i, k, inputs[k])
            elif i <= 5:
                assert inputs[k] == (0.4, 0.1, False), (i, k, inputs[k])
        for k in (3, 4, 5):
            assert inputs[k] == (0.4, 0.1, False), (i, k, inputs[k])


def test_an_agent_whose_status_stops_is_reported_silent_not_running() -> None:
    """The 18 Dec start-up: 40 agents alive (liveliness) but stuck compiling; their last Status said
    "running" with a second's counters. The run must say which agents went silent, and for how long."""
    keys = SwarmKeys("rec")
    rec = Recorder(load(SIM1), keys, "realtime")
    rec.clock_s = clock = Clock()

    def status(k: int, seq: int) -> None:
        rec.on_status(keys.status(k), encode(Status(who=f"agent/{k}", seq=seq, t_s=float(seq), state="running",
                                                    counters={"ticks": 20 * seq})))

    for i in range(12):  # 12 s: agents 1-3 report every second, agent 4 stops after 2 s, agent 5 never reports
        clock.now += 1.0
        for k in (1, 2, 3, 4):
            if k < 4 or i < 2:
                status(k, i)
    assert rec.silent_agents() == [(4, 10.0), (5, None)]
    stats = rec.message_stats(12.0, {})["per_agent"]
    assert stats["4"]["last_status"] == "running" and stats["4"]["last_status_age_s"] == 10.0
    assert stats["1"]["last_status_age_s"] == 0.0 and stats["5"]["last_status_age_s"] is None
    for i in range(12, 14):  # agent 4 back, agent 5 first heard: none silent
        clock.now += 1.0
        for k in range(1, 6):
            status(k, i)
    assert rec.silent_agents() == []
