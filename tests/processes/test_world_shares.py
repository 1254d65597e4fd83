"""`swarm run --world-shares`: the world as one share per vehicle (`swarm world --share K`, swarm.proc.share),
each beside its agent, integrating only its own vehicle and sensing the others from their poses, as
rovers do in the field (each carries its vehicle; the others' positions come over the radio)."""

from __future__ import annotations

import subprocess

import pytest
from process_helpers import CONFIGS, ROOT, run_ok, summary, swarm, trajectories

pytestmark = pytest.mark.processes


def test_a_swarm_of_world_shares_converges_like_one_world(tmp_path):
    out = tmp_path / "shares"
    run_ok(swarm("run", str(CONFIGS / "sim1_natural_tracking.toml"), "--clock", "realtime", "--duration", "60", "--lead", "90",
                 "--world-shares", "--out", str(out), "--json"), 400)
    s, z = summary(out), trajectories(out)
    e, t = z["error"][:, 0], z["t"]
    assert t[0] < 5.0, f"the vehicles started at t = {t[0]:.1f} s, after --lead"
    assert t[-1] - t[0] >= 55.0
    first, last = e[t < t[0] + 5.0].mean(), e[t > t[-1] - 5.0].mean()
    assert last < 0.75 * first, (first, last)  # one world: 14.7 m -> 7.0 m over the same 60 s (test_realtime)
    shares = s["messages"]["world_shares"]
    assert sorted(shares) == [str(k) for k in range(1, 6)] and s["messages"]["world"] is None
    for k, c in shares.items():
        assert c["steps"] > 0 and c["poses_received"] > 0 and c["live_agents"] == 5, (k, c)
    assert s["bounds_respected"] and not s["diverged"]
    assert not s["messages"]["total"]["rejects"]


@pytest.mark.parametrize("extra, why", [(("--clock", "lockstep"), "real time only"), (("--clock", "realtime", "--hosts", "1"), "--hosts")])
def test_world_shares_refuse_what_they_cannot_do(tmp_path, extra, why):
    done = subprocess.run(swarm("run", str(CONFIGS / "sim1_natural_tracking.toml"), "--world-shares", *extra, "--duration", "5",
                                "--out", str(tmp_path / "x")), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--world-shares" in done.stderr and why in done.stderr, done.stderr[-2000:]
    assert not (tmp_path / "x" / "summary.json").exists()
