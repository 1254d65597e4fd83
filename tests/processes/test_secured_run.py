"""A secured process swarm end to end (issue 14): ``swarm run`` with ``[runtime.security]`` creates a
CA and every certificate in the run directory, and the router and all children talk mutual TLS
under the generated access control. Then the attacks of the issue: a client without a
certificate or with another CA's cannot connect; a holder of rover 2's key (a stolen rover) floods
forged states of agent 3, commands of agent 3, a fake reference, a reshape and agent 2's pose, and
none of it reaches anyone (the recorder never sees it, no process counts a single reject), while
agent 2's own keys still work; an operator's ``swarm reshape`` does reach the reference."""

from __future__ import annotations

import time

import msgspec
import pytest
from process_helpers import CONFIGS, Probe, run_ok, start, summary, swarm, trajectories, wait_until

pytestmark = pytest.mark.processes


def test_a_secured_swarm_refuses_strangers_and_a_stolen_rovers_forgeries(tmp_path, reap):
    from swarm.security.keys import KeyDir
    from swarm.transport.codec import decode_any, encode
    from swarm.transport.messages import MAX_SEQ, AgentState, Command, Pose, ReferenceState, Reshape, Status
    from swarm.transport.session import Bus, TransportError, client_config

    config = tmp_path / "rovers5-secured.toml"
    config.write_text((CONFIGS / "rovers5.toml").read_text() + "\n[runtime.security]\nenabled = true\n")
    out = tmp_path / "run"
    launcher = start(swarm("run", str(config), "--clock", "realtime", "--duration", "22", "--out", str(out), "--json"),
                     tmp_path / "launcher.log")
    reap.append(launcher)
    endpoint = wait_until(lambda: (out / "router.txt").exists() and (out / "router.txt").read_text().strip(), 60, "router.txt")
    assert str(endpoint).startswith("tls/127.0.0.1:")
    port = int(str(endpoint).rsplit(":", 1)[1])
    name = (out / "swarm_name.txt").read_text().strip()
    prefix = f"swarm/{name}/"
    kd = KeyDir(out / "keys")
    statuses: dict[str, object] = {}
    seen: list[tuple[str, bytes]] = []
    states: list[bytes] = []

    def on_any(key: str, payload: bytes) -> None:
        seen.append((key, payload))
        if key.endswith("/status"):
            s = decode_any(payload)
            statuses[s.who] = s
        elif key == prefix + "agent/3/state":
            states.append(payload)

    with Probe(port, tls=kd.tls_files(f"recorder.{name}")) as probe:
        probe.subscribe(prefix + "**", on_any)
        wait_until(lambda: len(states) >= 20 and all(f"agent/{k}" in statuses for k in range(1, 6)) and "world" in statuses,
                   120, "a secured swarm running (agents ticking, the recorder hearing them)")

        # strangers: no certificate, or one of another CA with a genuine CN
        with pytest.raises(TransportError):
            Bus(client_config(port, connect_timeout_ms=2000))
        stranger = KeyDir.init(tmp_path / "stranger", name)
        forged_files = stranger.issue("agent", 2).files
        with pytest.raises(TransportError):
            Bus(client_config(port, connect_timeout_ms=2000, tls=type(forged_files)(kd.path / "ca.pem", forged_files.cert,
                                                                                    forged_files.key)))

        # a stolen rover 2: a member, flooding what it has no right to, then putting its own status
        state = msgspec.msgpack.decode(states[-1], type=AgentState)
        fake_state = encode(msgspec.structs.replace(state, seq=MAX_SEQ, z_hat=(500.0, 500.0), holding=False))
        fake_cmd = encode(Command(agent=3, seq=MAX_SEQ, t_s=1.0, step=-1, v_m_s=999.0, omega_rad_s=0.0))
        ref = ReferenceState(seq=MAX_SEQ, t_s=1.0, step=-1, r0=(30.0, 30.0), psi0=0.0, v0=1.0, v0_dot=0.0, omega0=0.0,
                             omega0_dot=0.0, c0=(1.0, 0.0), c0_dot=(0.0, 0.0), c0_ddot=(0.0, 0.0), G0=(1.0, 0.0, 0.0, 1.0),
                             G0_dot=(0.0,) * 4, G0_ddot=(0.0,) * 4, varpi0=0.0)
        reshape = Reshape(seq=MAX_SEQ, t_s=1.0, G_target=(5.0, 0.0, 0.0, 0.5), over_s=1.0, issued_by="operator")
        pose = Pose(agent=2, seq=MAX_SEQ, t_s=1.0, step=-1, r_world_m=(100.0, 100.0), psi_world_rad=0.0)
        forged = {"agent/3/state": fake_state, "agent/3/cmd": fake_cmd, "reference/state": encode(ref),
                  "reference/reshape/operator": encode(reshape), "agent/2/pose": encode(pose)}
        before = {who: dict(s.counters) for who, s in statuses.items()}
        with Bus(client_config(port, connect_timeout_ms=5000, tls=kd.tls_files(f"agent-2.{name}"))) as thief:
            marker = encode(Status(who="agent/2", seq=0, t_s=1.0, state="thief-marker"))
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:  # 20 Hz for 3 s, as the issue's attacks
                for key, payload in forged.items():
                    thief.put(prefix + key, payload)
                time.sleep(0.05)  # the flood's pace
            wait_until(lambda: (thief.put(prefix + "agent/2/status", marker), any(p == marker for _, p in seen))[1], 10,
                       "the stolen rover's own status reaching the recorder")
        assert not any(p in forged.values() for _, p in seen)  # nothing forged was delivered
        reported = {who: s.counters.get("received", 0) for who, s in statuses.items() if who.startswith("agent/")}
        wait_until(lambda: all(statuses[w].counters.get("received", 0) > reported[w] + 20 for w in reported), 20,
                   "every agent reporting again after the flood")
        for who, s in statuses.items():
            rejects = {k: v for k, v in s.counters.items() if k.startswith("reject_") and v != before.get(who, {}).get(k, 0)}
            assert not rejects, (who, rejects)  # no process ever received a forged message to reject

        # an operator reshapes through the secured router (swarm reshape finds the run's keys)
        applied = statuses["reference"].counters.get("reshapes_applied", 0)
        run_ok(swarm("reshape", "--run-dir", str(out), "--scale", "1.1", "--over", "2"), 60)
        wait_until(lambda: statuses["reference"].counters.get("reshapes_applied", 0) == applied + 1, 20, "the reshape applied")
    assert launcher.wait(180) == 0, (tmp_path / "launcher.log").read_text()[-3000:]
    s = summary(out)
    assert s["process_run"]["security"]["tls"] is True and f"agent-3.{name}" in s["process_run"]["security"]["members"]
    assert s["bounds_respected"]
    # the reshape is logged with its issuer (the operator of its key, which only operator-cli may put on) and
    # its blend starts where the reference acknowledged it, so the recorder's reference (the scenario's with
    # that reshape) and every published state agree, through the blend, to rounding (real time)
    [reshape_log] = s["process_run"]["reshapes"]
    assert reshape_log["issued_by"] == "cli" and reshape_log["start_from"] == "the reference's acknowledgement", reshape_log
    assert reshape_log["G_target"] == [1.1, 0.0, 0.0, 1.1] and reshape_log["over_s"] == 2.0
    assert -0.1 <= reshape_log["start_t_s"] - reshape_log["received_t_s"] <= 0.5, reshape_log  # on the next grid point
    ref = s["process_run"]["reference"]
    assert ref["published_states"] > 500 and ref["published_disagreeing"] == 0, ref
    assert ref["published_max_r0_gap_m"] < 1e-6 and ref["published_max_G0_gap"] < 1e-6 and ref["published_max_psi0_gap_rad"] < 1e-6, ref
    assert not s["messages"]["total"]["rejects"], s["messages"]["total"]["rejects"]


LOCKSTEP_S = 20.0  # rovers5 in lockstep: 400 steps of 50 ms
FLOOD_FROM_STEP, FLOOD_UNTIL_STEP = 40, 300  # the forgeries arrive while the run is under way, from t = 2 s to t = 15 s


def _secured_lockstep(config, keys, out, log):
    return start(swarm("run", str(config), "--clock", "lockstep", "--duration", str(LOCKSTEP_S), "--hosts", "1",
                       "--deadline", "30", "--keys", str(keys), "--out", str(out), "--json"), log)


def test_every_forgery_of_the_issue_leaves_a_secured_lockstep_run_as_an_undisturbed_one(tmp_path, reap):
    """Issue 14's acceptance: with mutual TLS and the generated ACL, the forged states (one with
    seq = 2⁶³ − 1 on agent/3/state, then plausible ones for agent 3), commands (a burst of v = 999 m/s
    on agent/2/cmd, and in a CommandBatch on the host's key host/1-5/cmd),
    reference (r0 shifted 20 m) and reshapes (signed "operator", and "cli", the real
    operator's name) put by members without the right (a stolen rover 2's key, and rover 3's for the
    commands) have no effect: the same config and seed in lockstep end exactly where an undisturbed
    run ends, the recorder measures against the scenario's reference, and the published reference
    agrees with it to rounding in both runs."""
    import numpy as np

    from swarm.config import load_scenario, reference_spec
    from swarm.core.reference import reference_at
    from swarm.security.keys import KeyDir
    from swarm.transport.codec import decode_any, encode
    from swarm.transport.messages import MAX_SEQ, AgentState, CommandBatch, Pose, ReferenceState, Reshape, Status, boot_id
    from swarm.transport.session import Bus, client_config

    config = CONFIGS / "rovers5.toml"
    name = "rovers5"
    keys = tmp_path / "keys"
    kd = KeyDir.init(keys, name)
    kd.issue("agent", 2)  # the thieves' certificates: valid members of the swarm, in its ACL
    kd.issue("agent", 3)

    undisturbed = tmp_path / "undisturbed"
    run0 = _secured_lockstep(config, keys, undisturbed, tmp_path / "undisturbed.log")
    reap.append(run0)
    assert run0.wait(900) == 0, (tmp_path / "undisturbed.log").read_text()[-3000:]

    out = tmp_path / "attacked"
    launcher = _secured_lockstep(config, keys, out, tmp_path / "attacked.log")
    reap.append(launcher)
    endpoint = wait_until(lambda: (out / "router.txt").exists() and (out / "router.txt").read_text().strip(), 120, "router.txt")
    port = int(str(endpoint).rsplit(":", 1)[1])
    prefix = f"swarm/{name}/"
    latest: dict[str, bytes] = {}
    seen: list[bytes] = []
    step = [-1]

    def on_any(key: str, payload: bytes) -> None:
        seen.append(payload)
        latest[key[len(prefix):]] = payload
        if key == prefix + "agent/1/pose":
            step[0] = max(step[0], decode_any(payload).step)

    forged: set[bytes] = set()
    with Probe(port, tls=kd.tls_files(f"recorder.{name}")) as probe:
        probe.subscribe(prefix + "**", on_any)
        # --hosts 1: the agents' commands go out in the host's CommandBatch (host/1-5/cmd, issue 18's host link)
        wait_until(lambda: step[0] >= FLOOD_FROM_STEP and all(k in latest for k in ("agent/3/state", "host/1-5/cmd", "reference/state")),
                   600, f"the run at step {FLOOD_FROM_STEP}")
        with Bus(client_config(port, connect_timeout_ms=5000, tls=kd.tls_files(f"agent-2.{name}"))) as thief2, \
                Bus(client_config(port, connect_timeout_ms=5000, tls=kd.tls_files(f"agent-3.{name}"))) as thief3:
            forger_boot = boot_id()
            first_step, rounds = step[0], 0
            while step[0] < FLOOD_UNTIL_STEP:
                assert launcher.poll() is None, "the run ended before the flood did"
                state = msgspec.msgpack.decode(latest["agent/3/state"], type=AgentState)
                cmd = next(c for c in msgspec.msgpack.decode(latest["host/1-5/cmd"], type=CommandBatch).items if c.agent == 2)
                ref = msgspec.msgpack.decode(latest["reference/state"], type=ReferenceState)
                if rounds == 0:  # the exact attack: the genuine message (same sender, same boot) with seq = 2⁶³ − 1
                    fake_state = msgspec.structs.replace(state, seq=MAX_SEQ)
                    fake_cmd = msgspec.structs.replace(cmd, seq=MAX_SEQ, v_m_s=999.0)
                else:  # plausible: the next seq of the genuine stream, agent 3 reporting itself 30 m off
                    fake_state = msgspec.structs.replace(state, seq=state.seq + 1, z_hat=(state.z_hat[0] + 30.0, state.z_hat[1]))
                    fake_cmd = msgspec.structs.replace(cmd, seq=cmd.seq + 1, v_m_s=999.0, omega_rad_s=0.0, holding=False)
                fake_ref = msgspec.structs.replace(ref, seq=ref.seq + 1, r0=(ref.r0[0] + 20.0, ref.r0[1]))
                G = (5.0, 0.0, 0.0, 0.5)  # the 30 m × 3 m line of the issue
                puts = [
                    (thief2, "agent/3/state", encode(fake_state)),
                    (thief3, "agent/2/cmd", encode(fake_cmd)),
                    (thief3, "host/1-5/cmd", encode(CommandBatch(host="1-5", seq=rounds, t_s=cmd.t_s, step=cmd.step, items=(fake_cmd,),
                                                                 boot=forger_boot))),  # the host's batch key: not agent 3's
                    (thief2, "reference/state", encode(fake_ref)),
                    (thief2, "reference/reshape/operator", encode(Reshape(seq=rounds, t_s=1.0, G_target=G, over_s=1.0,
                                                                          issued_by="operator", boot=forger_boot))),
                    (thief2, "reference/reshape/cli", encode(Reshape(seq=rounds, t_s=1.0, G_target=G, over_s=1.0,
                                                                     issued_by="cli", boot=forger_boot))),
                    (thief2, "agent/2/pose", encode(Pose(agent=2, seq=MAX_SEQ - rounds, t_s=1.0, step=-1, r_world_m=(100.0, 100.0),
                                                         psi_world_rad=0.0, boot=forger_boot))),
                ]
                for thief, key, payload in puts:
                    thief.put(prefix + key, payload)
                    forged.add(payload)
                rounds += 1
                # the flood's pace: a round each step the run takes, at least 20 Hz of wall time. (A fixed 20 Hz
                # gave 18 rounds over steps 42-300 once the host link made lockstep faster: the flood must
                # cover the steps, whatever the run's speed.)
                at, t_next = step[0], time.monotonic() + 0.05
                while step[0] == at and time.monotonic() < t_next:
                    time.sleep(0.001)
            last_step = step[0]
            marks = iter(range(MAX_SEQ))  # each marker its own seq: a repeated one would be a replay to reject

            markers: set[bytes] = set()

            def marked(thief, who: str) -> bool:
                marker = encode(Status(who=who, seq=next(marks), t_s=1.0, state="thief-marker", boot=forger_boot))
                markers.add(marker)
                thief.put(prefix + f"{who}/status", marker)
                return bool(markers & set(seen))

            for thief, who in ((thief2, "agent/2"), (thief3, "agent/3")):  # each thief's session did deliver its own puts
                markers.clear()
                wait_until(lambda thief=thief, who=who: marked(thief, who), 30, f"{who}'s own status key reaching the recorder")
        assert step[0] < round(LOCKSTEP_S / 0.05), "the run was over before the markers: the flood must overlap it"
    assert launcher.wait(900) == 0, (tmp_path / "attacked.log").read_text()[-3000:]
    assert first_step >= FLOOD_FROM_STEP and last_step >= FLOOD_UNTIL_STEP and rounds >= 20, (first_step, last_step, rounds)
    assert not forged & set(seen)  # nothing forged reached the recorder's probe

    a, b = summary(out), summary(undisturbed)
    za, zb = trajectories(out), trajectories(undisturbed)
    gap = float(np.abs(za["r"] - zb["r"]).max())
    print(f"\nsecured lockstep, {rounds} rounds of forgeries over steps {first_step}-{last_step}: final error "
          f"{a['final_error_m']!r} m attacked, {b['final_error_m']!r} m undisturbed; largest position gap {gap:.3g} m")
    assert za["r"].shape == zb["r"].shape
    assert gap <= 1e-9 and abs(a["final_error_m"] - b["final_error_m"]) <= 1e-9  # lockstep: noise is rounding
    scenario_ref = reference_spec(load_scenario(config))
    for s, z in ((a, za), (b, zb)):
        measure = reference_at(scenario_ref, z["t"], 0.05)  # what the summary must measure against: the scenario's
        np.testing.assert_allclose(z["r0"], measure.r0, rtol=0, atol=1e-9)
        np.testing.assert_allclose(z["G0"], measure.G0, rtol=0, atol=1e-12)
        assert s["process_run"]["security"]["tls"] is True and s["bounds_respected"]
        assert not s["messages"]["total"]["rejects"], s["messages"]["total"]["rejects"]  # no process received a forgery
        assert not s["messages"]["total"]["recorder_rejects"], s["messages"]["total"]["recorder_rejects"]
        assert s["messages"]["world"]["cmd_clamped"] == 0 and s["messages"]["total"]["missed_ticks"] == 0
        assert s["process_run"]["reshapes"] == []
        ref = s["process_run"]["reference"]
        assert ref["published_disagreeing"] == 0 and ref["published_states"] >= round(LOCKSTEP_S / 0.05), ref
        assert ref["published_max_r0_gap_m"] < 1e-9 and ref["published_max_G0_gap"] < 1e-9, ref
    np.testing.assert_allclose(za["r0"], zb["r0"], rtol=0, atol=0)
