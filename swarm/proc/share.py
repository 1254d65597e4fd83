"""One vehicle's share of the world, on its own host (real time only): ``swarm world --share K``, and
``swarm run --world-shares`` (one per vehicle, beside its agent; with ``--netns`` in its namespace,
through its link; tests/processes/test_world_shares.py).

In the field each rover carries its own vehicle and gateway (docs/companion.md): its commands never
cross the radio, and it senses the others from their poses, which do (GNSS + heading of both
vehicles, the neighbours' gateways subtract: gateways/mavlink/bridge.py). A share is that, simulated:

- it integrates vehicle K alone, exactly, with the (v, ω) agent K commanded
  (:func:`swarm.sim.plant.step_unicycle_complex`, as ``swarm world``), and publishes its Pose;
- it receives every other vehicle's Pose and carries it forward to the time of use along the pose's
  own (v, ω) (the same integrator, from the pose's ``t_s`` on the shared epoch, so the radio's delay
  is taken out); a vehicle whose latest pose arrived more than ``pose_max_age_s`` ago is not sensed;
- it publishes agent K's Sensing at ``rate_hz`` from these positions: the scenario's neighbours
  (switching schedule, or within ``r_out_m``) among the vehicles it has fresh poses of, the
  reference relative to it when pinned (r0 of the latest ReferenceState carried to now along v0).

Poses are published on a grid of the epoch's clock (every ``record_dt_s``, ``seq`` = the grid index),
so the recorder's pose rounds (a real-time round: every agent's pose of one ``seq``) line up across
shares. Each share reports ``done`` (Status on ``proc/world-K/status``) once ``duration_s`` has run
from its start: every agent and the reference alive, and t ≥ 0 (``swarm run --lead``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from swarm.errors import ConfigError, MessageError
from swarm.proc.common import Lifecycle, Loaded
from swarm.proc.world import WorldProcess
from swarm.sim.plant import step_unicycle_complex
from swarm.transport.keys import Kind
from swarm.transport.messages import Pose, Status, boot_id
from swarm.transport.session import Bus

POSE_MAX_AGE_S = 0.5
"""A vehicle whose latest pose arrived longer ago than this is not sensed (the gateway's default is 1 s)."""


class WorldShare(WorldProcess):
    """Vehicle ``k`` of the scenario, its sensing and its pose (module docstring)."""

    def __init__(self, loaded: Loaded, bus: Bus, life: Lifecycle, k: int, *, pose_max_age_s: float = POSE_MAX_AGE_S, **kwargs) -> None:
        super().__init__(loaded, bus, life, **kwargs)
        if self.clock != "realtime":
            raise ConfigError("a world share runs in real time only (lockstep needs one world: swarm world)", "--share")
        if not 1 <= k <= self.N:
            raise ConfigError(f"share {k} is not in 1..{self.N} of this scenario", "--share")
        self.k = k
        self.runtime = loaded.scenario.runtime
        self.pose_max_age_s = pose_max_age_s
        self.pose_at = np.full(self.N, -math.inf)  # monotonic s of each other vehicle's latest pose
        self.pose_at[k - 1] = math.inf  # own: always fresh
        self.name = f"world-{k}"
        self.counters.update({"poses_received": 0, "poses_stale_skipped": 0})
        self._last_grid = -1  # the record-grid index of the last poses published (poses_due)

    # ---- inputs -------------------------------------------------------------------------------------------
    def on_pose(self, key: str, payload: bytes, arrived_s: float | None = None) -> None:
        try:
            parsed, msg = self.validator(key, payload)
        except MessageError:
            return
        j = parsed.agent
        if j is None or j == self.k or not 1 <= j <= self.N:
            return
        i = j - 1
        now_t = time.time() - self.epoch
        lag = min(max(0.0, now_t - msg.t_s), self.pose_max_age_s)  # carry it to now along its own (v, ω)
        r, psi = step_unicycle_complex(np.array([complex(*msg.r_world_m)]), np.array([msg.psi_world_rad]),
                                       np.array([msg.v_m_s]), np.array([msg.omega_rad_s]), lag)
        self.r[i], self.psi[i], self.v[i], self.om[i] = r[0], psi[0], msg.v_m_s, msg.omega_rad_s
        self._distances = None  # moved in place: WorldProcess.distances() computes them again
        self.pose_at[i] = time.monotonic() if arrived_s is None else arrived_s
        self.counters["poses_received"] += 1

    def live(self) -> list[int]:
        return [self.k] if self.alive.get(self.k) else []

    def apply_realtime(self, now: float) -> None:
        """Only this share's vehicle follows its commands (clamped to the actuators' box at receipt, as the
        world does); the others keep the (v, ω) of their latest poses."""
        i = self.k - 1
        if self.alive.get(self.k, False) and now - self.cmd_t[i] <= self.cmd_timeout_s:
            self.v[i], self.om[i] = self.cmd_v[i], self.cmd_om[i]
        else:
            self.v[i] = self.om[i] = 0.0
            self.counters["held_vehicles"] += 1

    def neighbour_sets(self, t: float, step: int) -> tuple[list[list[int]], list[bool]]:
        sets, pinned = super().neighbour_sets(t, step)
        now = time.monotonic()
        fresh = now - self.pose_at <= self.pose_max_age_s
        i = self.k - 1
        kept = [j for j in sets[i] if fresh[j - 1]]
        self.counters["poses_stale_skipped"] += len(sets[i]) - len(kept)
        sets[i] = kept
        return sets, pinned

    # ---- outputs ------------------------------------------------------------------------------------------
    def publish_poses(self, t: float, step: int) -> None:
        i = self.k - 1
        grid = self.st.record_dt
        self.bus.publish(self.keys.pose(self.k), Pose(agent=self.k, seq=max(0, math.floor(t / grid)), t_s=max(0.0, t), step=-1,
                                                      r_world_m=(float(self.r[i].real), float(self.r[i].imag)),
                                                      psi_world_rad=float(self.psi[i]), v_m_s=float(self.v[i]),
                                                      omega_rad_s=float(self.om[i]), boot=boot_id()))

    def status(self, state: str = "running", detail: str = "") -> None:
        c = dict(self.counters)
        c["live_agents"] = len([j for j in range(1, self.N + 1) if self.alive.get(j)])
        c.update(self.validator.counter.as_status_counters())
        self.bus.publish(self.keys.proc_status(self.name), Status(
            who=self.name, seq=self.seq["status"], t_s=max(0.0, time.time() - self.epoch), state=state,
            detail=(detail or "; ".join(self.events[-8:]))[:1024], counters=c, boot=boot_id()))
        self.seq["status"] += 1

    # ---- the clock ----------------------------------------------------------------------------------------
    def after_physics_step(self, t: float) -> None:
        """One vehicle's share measures no pair: it holds only its own vehicle exactly."""

    def poses_due(self, i: int, t: float) -> bool:
        """On the epoch's record grid (not every k-th step), so the shares' pose rounds line up."""
        grid = math.floor(t / self.st.record_dt)
        if grid > self._last_grid:
            self._last_grid = grid
            return True
        return False

    async def run(self) -> None:
        import asyncio

        keys = self.keys
        self.subs = [self.bus.subscribe(keys.cmd(self.k), self.on_cmd, poll=True),
                     self.bus.subscribe(keys.reference_state(), self.on_reference, poll=True),
                     self.bus.subscribe(keys.all_of_kind(Kind.POSE), self.on_pose, wake=False)]
        self.bus.subscribe_liveliness(keys.all_alive(), self.on_alive)
        from swarm.proc.sessions import state_reliability

        self.bus.publisher(keys.sensing(self.k), reliability=state_reliability(self.runtime, self.clock))
        self.bus.publisher(keys.pose(self.k), reliability=state_reliability(self.runtime, self.clock))
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.realtime(), name=f"{self.name}-clock")
            tg.create_task(self.status_loop(), name=f"{self.name}-status")
            tg.create_task(self.life.watchdog(), name=f"{self.name}-watchdog")
        self.status("stopped")
