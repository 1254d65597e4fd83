"""Hostile or broken input on a running swarm: every agent keeps ticking, rejects are counted per
reason, commands stay finite and inside the bounds."""

from __future__ import annotations

import os
import time

import msgspec
import numpy as np
import pytest
from process_helpers import CONFIGS, Probe, router_port, start, summary, swarm, trajectories, wait_until

pytestmark = pytest.mark.processes


def test_bad_input_is_rejected_and_counted(tmp_path, reap):
    from swarm.transport.codec import REORDER_WINDOW, REORDER_WINDOW_S, decode_any, encode
    from swarm.transport.messages import AgentState, Pose, Sensing

    out = tmp_path / "run"
    launcher = start(swarm("run", str(CONFIGS / "sim1_natural_tracking.toml"), "--clock", "realtime", "--duration", "25",
                           "--out", str(out), "--json"), tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    name = (out / "swarm_name.txt").read_text().strip()
    captured: list[bytes] = []
    statuses: dict[str, object] = {}
    cmds: list[tuple[float, float]] = []

    def on_status(key: str, payload: bytes) -> None:
        statuses[key] = decode_any(payload)

    def on_cmd(_key: str, payload: bytes) -> None:
        m = decode_any(payload)
        cmds.append((m.v_m_s, m.omega_rad_s))

    with Probe(port) as probe:
        probe.subscribe(f"swarm/{name}/agent/2/state", lambda _k, p: captured.append(p))
        probe.subscribe(f"swarm/{name}/agent/*/status", on_status)
        probe.subscribe(f"swarm/{name}/agent/*/cmd", on_cmd)
        def far_behind() -> bool:  # captured[0] beyond the reorder window of the receivers (codec.REORDER_WINDOW_S)
            if len(captured) < 40:
                return False
            first, last = decode_any(captured[0]), decode_any(captured[-1])
            rate = (last.seq - first.seq) / max(last.t_s - first.t_s, 1e-9)
            return last.seq - first.seq > REORDER_WINDOW + rate * REORDER_WINDOW_S + 20

        wait_until(far_behind, 90, "agent 2 publishing states for longer than the reorder window")

        def ticks() -> dict[str, int]:
            return {k: s.counters.get("ticks", 0) for k, s in dict(statuses).items()}

        wait_until(lambda: len(ticks()) == 5 and min(ticks().values()) > 0, 30, "five agents ticking")
        before = ticks()
        bus = probe.bus
        state_key = f"swarm/{name}/agent/2/state"
        good = msgspec.msgpack.decode(captured[-1], type=AgentState)
        bus.put(state_key, os.urandom(64))  # random bytes
        bus.put(state_key, b"\x93\x01\x02\x03")  # msgpack, wrong schema
        bus.put(state_key, encode(Pose(agent=2, seq=10**9, t_s=1.0, step=-1, r_world_m=(0.0, 0.0), psi_world_rad=0.0)))  # wrong type
        bus.put(state_key, encode(msgspec.structs.replace(good, seq=good.seq + 10**6, v_hat=float("nan"))))  # NaN
        bus.put(state_key, encode(msgspec.structs.replace(good, seq=good.seq + 10**6, z_hat=(float("inf"), 0.0))))  # inf
        bus.put(state_key, encode(msgspec.structs.replace(good, seq=good.seq + 10**6, v_hat=1e9)))  # magnitude
        bus.put(state_key, encode(msgspec.structs.replace(good, sender=3, seq=good.seq + 10**6)))  # wrong sender id
        bus.put(state_key, captured[-1])  # a replay (or overtaken, if a newer one arrived meanwhile)
        bus.put(state_key, captured[-30])  # overtaken: a network drop (reordered), not a reject
        bus.put(state_key, captured[0])  # beyond the reorder window: a seq reject
        # a flood of ~1000 msgs/s for 3 s on agent 1's sensing key: garbage, NaN sensing, replays
        bad_sensing = encode(Sensing(agent=1, seq=10**12, t_s=1.0, step=-1, psi=float("nan"), v_meas=0.0, omega_meas=0.0))
        sensing_key = f"swarm/{name}/agent/1/sensing"
        t_end = time.monotonic() + 3.0
        sent = 0
        next_t = time.monotonic()
        while time.monotonic() < t_end:
            bus.put(sensing_key, os.urandom(48) if sent % 2 else bad_sensing)
            sent += 1
            next_t += 0.001
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)  # pacing the flood at 1000 msgs/s
        assert sent > 2500
        after = wait_until(lambda: all(ticks().get(k, 0) > before[k] + 40 for k in before) and ticks(), 20,
                           "every agent ticking on after the flood")
        assert all(after[k] > before[k] for k in before)
    assert launcher.wait(120) == 0, (tmp_path / "launcher.log").read_text()[-3000:]
    s, z = summary(out), trajectories(out)
    rejects = s["messages"]["total"]["rejects"]
    for reason in ("decode", "type", "non_finite", "magnitude", "sender", "seq"):
        assert rejects.get(reason, 0) > 0, (reason, rejects)
    # the old state 30 behind was overtaken: a network drop, counted apart from the rejects
    assert s["messages"]["total"]["network_drops"].get("reordered", 0) > 0, s["messages"]["total"]
    a1 = s["messages"]["per_agent"]["1"]["rejects"]
    assert a1.get("decode", 0) + a1.get("non_finite", 0) >= 2000, a1  # the flood reached agent 1 and was rejected
    assert s["bounds_respected"]
    assert cmds and np.all(np.isfinite(np.asarray(cmds)))
    lo, hi = s["v_bounds"]
    wlo, whi = s["omega_bounds"]
    c = np.asarray(cmds)
    assert (c[:, 0] >= lo).all() and (c[:, 0] <= hi).all() and (c[:, 1] >= wlo).all() and (c[:, 1] <= whi).all()
    assert np.all(np.isfinite(z["v"])) and np.all(np.isfinite(z["r"]))
