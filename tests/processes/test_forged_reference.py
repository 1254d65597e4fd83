"""A fake reference on a plain (security off) real-time swarm, issue 14: a stranger on the router puts
plausible ``ReferenceState`` messages, the genuine ones with r0 shifted 20 m, at 100 Hz (twice the
reference's rate) for most of the run. Before issue 14 the launcher's recorder took r0, ψ0 and G0
from whatever arrived on ``reference/state``, so the summary measured the formation against the
fake. Now it computes the reference from the scenario: the record's r0 and G0 are the scenario's,
the summary reports the published states that disagreed with it (by 20 m), and the genuine stream
agrees with it to rounding. The agents may well be steered (security on prevents that:
tests/processes/test_secured_run.py); the summary then says so with a large final error."""

from __future__ import annotations

import time

import msgspec
import numpy as np
import pytest
from process_helpers import CONFIGS, Probe, router_port, start, summary, swarm, trajectories, wait_until

pytestmark = pytest.mark.processes

CONFIG = CONFIGS / "rovers5.toml"
DURATION_S = 22.0
SHIFT_M = 20.0


def test_a_fake_reference_stream_does_not_move_the_summarys_measure(tmp_path, reap):
    from swarm.config import load_scenario, reference_spec
    from swarm.core.reference import reference_at
    from swarm.transport.codec import encode
    from swarm.transport.messages import ReferenceState, boot_id

    out = tmp_path / "run"
    launcher = start(swarm("run", str(CONFIG), "--clock", "realtime", "--duration", str(DURATION_S), "--out", str(out), "--json"),
                     tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    name = (out / "swarm_name.txt").read_text().strip()
    key = f"swarm/{name}/reference/state"
    forger_boot = boot_id()
    genuine: list[ReferenceState] = []

    def on_reference(_key: str, payload: bytes) -> None:
        m = msgspec.msgpack.decode(payload, type=ReferenceState)
        if m.boot != forger_boot:
            genuine.append(m)

    sent = 0
    with Probe(port) as probe:
        probe.subscribe(key, on_reference)
        wait_until(lambda: len(genuine) >= 50, 120, "the reference publishing")
        t_end = time.monotonic() + DURATION_S - 6.0
        while time.monotonic() < t_end and launcher.poll() is None:
            g = genuine[-1]
            fake = msgspec.structs.replace(g, seq=sent, boot=forger_boot, r0=(g.r0[0] + SHIFT_M, g.r0[1]))
            probe.bus.put(key, encode(fake))
            sent += 1
            time.sleep(0.01)  # the forger's pace: 100 Hz
    assert launcher.wait(180) == 0, (tmp_path / "launcher.log").read_text()[-3000:]
    assert sent > 500
    s, z = summary(out), trajectories(out)
    spec = reference_spec(load_scenario(CONFIG))
    dt = 0.05
    # the summary measured against the scenario's reference, not against what arrived
    measure = reference_at(spec, z["t"], dt)
    np.testing.assert_allclose(z["r0"], measure.r0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(z["G0"], measure.G0, rtol=0, atol=1e-9)
    # and the genuine reference process published exactly that (real time: to rounding)
    t_pub = np.array([m.t_s for m in genuine])
    want = reference_at(spec, t_pub, dt)
    r0_gap = np.hypot(*(np.array([m.r0 for m in genuine]) - want.r0).T).max()
    G0_gap = np.abs(np.array([m.G0 for m in genuine]) - want.G0.reshape(-1, 4)).max()
    assert r0_gap < 1e-6 and G0_gap < 1e-9, (r0_gap, G0_gap)
    # the summary says what was published: the forger's states 20 m off, counted
    ref = s["process_run"]["reference"]
    print(f"\n{sent} fake reference states; summary: {ref}; final error {s['final_error_m']:.2f} m")
    assert ref["published_disagreeing"] >= 0.9 * sent, ref
    assert ref["published_max_r0_gap_m"] == pytest.approx(SHIFT_M, abs=0.5), ref
    assert ref["published_states"] >= ref["published_disagreeing"] + len(genuine) - 60, ref  # the probe may have heard a few more
    # the formation's error is the one against the scenario's reference, whatever the fake made the agents do
    e = z["error"][:, 0]
    assert s["final_error_m"] == pytest.approx(float(e[-1]), abs=1e-9)
    assert np.isfinite(e).all()
