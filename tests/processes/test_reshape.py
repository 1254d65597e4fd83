"""`swarm reshape` against a running swarm: the formation reaches the new shape, inputs stay in bounds."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from process_helpers import CONFIGS, ROOT, Probe, router_port, start, summary, swarm, trajectories, wait_until

pytestmark = pytest.mark.processes

CONFIG = CONFIGS / "sim5_with_saturation.toml"  # settles in ~40 s (0.1 m)
DURATION = 75.0
RESHAPE_AT = 42.0
SCALE = 1.5


def test_reshape_cli_rejects_bad_input(tmp_path):
    for args in (["--scale", "nan"], ["--scale", "2", "--over", "0"], ["--matrix", "1,2,2,4"], ["--matrix", "1,2,3"],
                 ["--scale", "inf"], [], ["--scale", "2", "--matrix", "1,0,0,1"],
                 # the issuer names the reshape's key reference/reshape/<operator>
                 ["--scale", "2", "--issued-by", "Jane Doe"], ["--scale", "2", "--issued-by", "a/b"],
                 ["--scale", "2", "--operator", "alice", "--issued-by", "bob"]):
        proc = subprocess.run(swarm("reshape", *args, "--router", "tcp/127.0.0.1:1", "--name", "x"), cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.startswith("error: "), proc.stderr
        assert "Traceback" not in proc.stderr


def test_live_reshape_reaches_new_shape(tmp_path, reap):
    out = tmp_path / "run"
    launcher = start(swarm("run", str(CONFIG), "--clock", "lockstep", "--duration", str(DURATION), "--out", str(out), "--json"),
                     tmp_path / "launcher.log")
    reap.append(launcher)
    port = router_port(out)
    name = (out / "swarm_name.txt").read_text().strip()
    sim_t = [0.0]
    with Probe(port) as probe:
        from swarm.transport.codec import decode_any

        probe.subscribe(f"swarm/{name}/agent/1/pose", lambda _k, p: sim_t.__setitem__(0, decode_any(p).t_s))
        wait_until(lambda: sim_t[0] >= RESHAPE_AT, 300, f"simulated time {RESHAPE_AT} s")
    proc = subprocess.run(swarm("reshape", "--scale", str(SCALE), "--over", "4", "--run-dir", str(out)), cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert launcher.wait(400) == 0, (tmp_path / "launcher.log").read_text()[-3000:]
    s, z = summary(out), trajectories(out)
    t, e, G0 = z["t"], z["error"][:, 0], z["G0"]
    before = (t > RESHAPE_AT - 3) & (t < RESHAPE_AT)
    assert e[before].max() < 0.2  # converged before the reshape
    # G0 after the blend is SCALE × the scenario's G0(t); before it, unchanged
    from swarm.config import load_scenario, reference_spec
    from swarm.core.reference import reference_on_grid

    plain = reference_on_grid(reference_spec(load_scenario(CONFIG)), t).G0
    late = t > t[-1] - 10
    assert np.allclose(G0[late], SCALE * plain[late], atol=1e-6)
    assert np.allclose(G0[t < RESHAPE_AT - 1], plain[t < RESHAPE_AT - 1], atol=1e-9)
    assert e[(t > RESHAPE_AT) & (t < RESHAPE_AT + 8)].max() > 0.2  # the shape did change
    assert e[t > t[-1] - 3].max() < 0.1  # and the formation reached it
    assert s["bounds_respected"]
    assert s["process_run"]["interrupted"] is False
    ref = s["messages"]["reference"]
    assert ref["reshapes_applied"] == 1
    # logged with its issuer; its blend starts where the reference acknowledged it, so the recorder's
    # reference (the scenario's with that reshape) and every published state agree to rounding (lockstep)
    [log] = s["process_run"]["reshapes"]
    assert log["issued_by"] == "cli" and log["start_from"] == "the reference's acknowledgement", log
    assert log["G_target"] == [SCALE, 0.0, 0.0, SCALE] and log["over_s"] == 4.0
    assert log["start_t_s"] >= RESHAPE_AT and abs(log["start_t_s"] - log["received_t_s"]) < 1.0, log
    report = s["process_run"]["reference"]
    assert report["published_disagreeing"] == 0 and report["published_states"] >= round(DURATION / 0.01), report  # dt_s = 0.01
    assert report["published_max_r0_gap_m"] < 1e-9 and report["published_max_G0_gap"] < 1e-9, report
    blend = (t >= log["start_t_s"]) & (t <= log["start_t_s"] + 4.0)
    assert blend.sum() >= 30 and np.allclose(G0[t < log["start_t_s"]], plain[t < log["start_t_s"]], atol=1e-12)
