"""The forged-sequence attack of issue 14 on a running real-time swarm, security off: a plain Zenoh
client of the swarm's router puts ONE copy of agent 3's latest state with ``seq = 2⁶³ − 1`` on
``agent/3/state``, and one of agent 2's latest command with ``seq = 2⁶³ − 1`` on ``agent/2/cmd``.
Before issue 14 every neighbour then rejected the real agent 3 for the rest of the run, and the
world agent 2's commands. Now nobody is silenced for more than 1 s: at 20 Hz, 1 s of silence is
20 genuine messages dropped by the sequence check, and each neighbour's (and the world's) ``reject_seq``
+ ``drop_reordered`` counters grow by the forged message itself and at most that many more, observed over 3 s.
Then a forgery the jump bound cannot refuse (40 ahead of the genuine seq, i.e. 2 s of a 20 Hz
stream) is accepted once, and the genuine stream takes its sequence back within 1 s."""

from __future__ import annotations

import msgspec
import pytest
from process_helpers import CONFIGS, Probe, router_port, start, summary, swarm, wait_until

pytestmark = pytest.mark.processes

CONFIG = CONFIGS / "rovers5.toml"  # 5 agents at 20 Hz in real time; everyone is everyone's neighbour
RATE_HZ = 20.0
SILENCE_LIMIT_S = 1.0
OBSERVE_S = 3.0  # the attack would have cost 60 rejects per receiver by then


def test_one_forged_max_seq_silences_nobody_for_more_than_a_second(tmp_path, reap):
    from swarm.transport.codec import decode_any, encode
    from swarm.transport.messages import MAX_SEQ, AgentState, Command

    out = tmp_path / "run"
    launcher = start(swarm("run", str(CONFIG), "--clock", "realtime", "--duration", "22", "--out", str(out), "--json"),
                     tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    name = (out / "swarm_name.txt").read_text().strip()
    prefix = f"swarm/{name}/"
    states: list[bytes] = []
    cmds: list[bytes] = []
    statuses: dict[str, list] = {}  # who → every Status received, in order

    def on_status(_key: str, payload: bytes) -> None:
        s = decode_any(payload)
        statuses.setdefault(s.who, []).append(s)

    receivers = ["agent/1", "agent/2", "agent/4", "agent/5"]  # agent 3's neighbours

    def rejects(who: str) -> int:  # dropped by the sequence check: rejects, and messages it took for overtaken ones
        c = statuses[who][-1].counters
        return c.get("reject_seq", 0) + c.get("drop_reordered", 0)

    def reports(who: str) -> int:
        return len(statuses.get(who, ()))

    def attack(payloads: dict[str, bytes], who_sees: dict[str, str], forged_rejected: int) -> None:
        """Put each forged payload once (each receiver sees one, and rejects ``forged_rejected`` of
        them); wait until every receiver counted a reject and then reported for OBSERVE_S more
        seconds; at most SILENCE_LIMIT_S of genuine messages were rejected."""
        before = {who: rejects(who) for who in who_sees}
        for key, payload in payloads.items():
            probe.bus.put(prefix + key, payload)
        wait_until(lambda: all(rejects(who) > before[who] for who in who_sees), 10, "every receiver counting the forgery")
        counted = {who: reports(who) for who in who_sees}
        wait_until(lambda: all(reports(who) >= counted[who] + OBSERVE_S for who in who_sees), 10 + OBSERVE_S,
                   f"{OBSERVE_S} s more of statuses")
        for who, stream in who_sees.items():
            genuine_rejected = rejects(who) - before[who] - forged_rejected
            assert genuine_rejected <= SILENCE_LIMIT_S * RATE_HZ, (who, stream, genuine_rejected)

    with Probe(port) as probe:
        probe.subscribe(prefix + "agent/3/state", lambda _k, p: states.append(p))
        probe.subscribe(prefix + "agent/2/cmd", lambda _k, p: cmds.append(p))
        probe.subscribe(prefix + "agent/*/status", on_status)
        probe.subscribe(prefix + "proc/*/status", on_status)
        wait_until(lambda: len(states) >= 40 and len(cmds) >= 40, 90, "agents 3 and 2 publishing")
        wait_until(lambda: all(reports(w) >= 2 and statuses[w][-1].counters.get("received", 0) > 0 for w in receivers)
                   and reports("world") >= 2 and statuses["world"][-1].counters.get("steps", 0) > 0, 30,
                   "neighbours ticking and the world stepping")

        # 1. the exact attack: the genuine message (same sender, same boot id) with seq = 2⁶³ − 1
        state = msgspec.msgpack.decode(states[-1], type=AgentState)
        cmd = msgspec.msgpack.decode(cmds[-1], type=Command)
        assert state.boot != 0 and cmd.boot != 0  # revision-2 senders
        attack({"agent/3/state": encode(msgspec.structs.replace(state, seq=MAX_SEQ)),
                "agent/2/cmd": encode(msgspec.structs.replace(cmd, seq=MAX_SEQ))},
               {**{who: "agent 3's state" for who in receivers}, "world": "agent 2's command"}, forged_rejected=1)

        # 2. a forgery inside the jump bound: 40 ahead of the latest genuine seq, accepted once
        state = msgspec.msgpack.decode(states[-1], type=AgentState)
        before = {who: statuses[who][-1].counters.get("seq_recoveries", 0) for who in receivers}
        attack({"agent/3/state": encode(msgspec.structs.replace(state, seq=state.seq + 40))},
               {who: "agent 3's state" for who in receivers}, forged_rejected=0)
        assert all(statuses[who][-1].counters.get("seq_recoveries", 0) == before[who] + 1 for who in receivers)
    assert launcher.wait(120) == 0, (tmp_path / "launcher.log").read_text()[-3000:]
    s = summary(out)
    assert s["bounds_respected"]
