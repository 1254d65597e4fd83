"""``swarm sitl up|down`` (deploy/sitl/launch.py): everything comes up, and goes down by PID with no orphans.

The stand-in variant always runs; the SITL variant runs when ``ARDUPILOT_SITL`` names an ``ardurover``
binary (and ``ARDUPILOT_SITL_DEFAULTS`` optionally its ``--defaults`` files, comma separated).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIG = REPO_ROOT / "configs" / "rovers5.toml"
UP_TIMEOUT_S = 60.0
DOWN_TIMEOUT_S = 45.0


def alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def start_launcher(run_dir: Path, *extra: str, config: Path = CONFIG) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    args = [sys.executable, "-m", "swarm", "sitl", "up", "--config", str(config), "--run-dir", str(run_dir), "--json", *extra]
    return subprocess.Popen(args, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def read_event(process: subprocess.Popen, name: str, timeout_s: float) -> dict:
    """The first JSON line ``{"event": name, …}`` on the launcher's stdout before the deadline."""
    assert process.stdout is not None
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or process.poll() is not None:
            process.kill()
            _, err = process.communicate(timeout=10)
            raise AssertionError(f"launcher: no {name!r} event (rc {process.returncode}):\n{err[-3000:]}")
        ready, _, _ = select.select([process.stdout], [], [], remaining)
        if ready:
            line = process.stdout.readline()
            if line.startswith("{") and json.loads(line).get("event") == name:
                return json.loads(line)


def stop_and_check(process: subprocess.Popen, pids: dict[str, int], run_dir: Path, how: str) -> dict:
    if how == "sigint":
        process.send_signal(signal.SIGINT)
    else:
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
        down = subprocess.run([sys.executable, "-m", "swarm", "sitl", "down", "--run-dir", str(run_dir)],
                              cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=DOWN_TIMEOUT_S + 30)
        assert down.returncode == 0, down.stderr
    try:
        _out, err = process.communicate(timeout=DOWN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    assert process.returncode == 0, err[-3000:]
    left = {name: pid for name, pid in pids.items() if alive(pid)}
    assert not left, f"processes left behind: {left}"
    summary = json.loads((run_dir / "launch.json").read_text())
    assert summary["exit_codes"] and all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    return summary


@pytest.mark.processes
@pytest.mark.parametrize("how", ["sigint", "down"])
def test_standin_launch_comes_up_and_goes_down_cleanly(tmp_path, how):
    run_dir = tmp_path / "run"
    process = start_launcher(run_dir, "--standin", "--count", "2", "--duration", "600", "--base-port", "0", "--lead", "3")
    try:
        up = read_event(process, "up", UP_TIMEOUT_S)
        pids = up["pids"]
        assert set(pids) == {"router", "standin-1", "standin-2", "gateway-1", "gateway-2", "reference", "agent-1", "agent-2"}
        assert all(alive(pid) for pid in pids.values()), pids
        recorded = json.loads((run_dir / "pids.json").read_text())
        assert recorded["launcher"] == process.pid
        assert {c["name"]: c["pid"] for c in recorded["children"]} == pids
        for name in pids:
            assert (run_dir / "logs" / f"{name}.log").is_file()
        assert (run_dir / "config.toml").read_text() == CONFIG.read_text()
    except BaseException:
        process.kill()
        raise
    summary = stop_and_check(process, pids, run_dir, how)
    assert summary["stop_reason"] == ("SIGINT" if how == "sigint" else "SIGTERM")
    gateway_log = (run_dir / "logs" / "gateway-1.log").read_text()
    assert '"event": "controlling"' in gateway_log and '"event": "stopped"' in gateway_log


def test_bad_launch_input_exits_2_naming_the_field(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    cases = [
        (["--ardurover", str(tmp_path / "missing")], "--ardurover"),
        (["--standin", "--count", "9"], "--count"),
        (["--standin", "--defaults", str(tmp_path / "none.parm")], "--defaults"),
    ]
    for extra, field in cases:
        p = subprocess.run([sys.executable, "-m", "swarm", "sitl", "up", "--config", str(CONFIG), "--run-dir",
                            str(tmp_path / "r"), *extra], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, (extra, p.stderr)
        assert field in p.stderr and "Traceback" not in p.stderr, p.stderr


SITL = os.environ.get("ARDUPILOT_SITL")


@pytest.mark.processes
@pytest.mark.skipif(not SITL, reason="set ARDUPILOT_SITL to an ardurover SITL binary (e.g. ardupilot/build/sitl/bin/ardurover) "
                                   "to run the launcher against real ArduPilot SITL")
def test_real_sitl_launch_records_the_run_and_goes_down_cleanly(tmp_path):
    """The README's command on real SITL (two rovers): the project's defaults arm them, the record, the
    clocks and zero rejects as with the stand-in; ARDUPILOT_SITL_PRELOAD is passed as --sitl-preload
    (SITL listens on every interface otherwise). SITL streams lat = lon = 0 for its first seconds."""
    assert SITL is not None
    if not (Path(SITL).is_file() and os.access(SITL, os.X_OK)):
        pytest.skip(f"ARDUPILOT_SITL={SITL} is not an executable file")
    extra = ["--ardurover", SITL, "--ready-timeout", "240", "--lead", "10"]
    if os.environ.get("ARDUPILOT_SITL_DEFAULTS"):
        extra += ["--defaults", os.environ["ARDUPILOT_SITL_DEFAULTS"]]
    if os.environ.get("ARDUPILOT_SITL_PRELOAD"):
        extra += ["--sitl-preload", os.environ["ARDUPILOT_SITL_PRELOAD"]]
    s = run_and_check_record(tmp_path / "run", extra, 40.0, up_timeout_s=300.0, homes=[[-5.0, -3.0], [5.0, -3.0]])
    events = s["process_run"]["events"]
    assert not [e for e in events if "beyond loopback" in e] or not os.environ.get("ARDUPILOT_SITL_PRELOAD"), events
    print(f"SITL run: settle 0.1 m {s['settle_time_0p1_s']}, final error {s['final_error_m']:.3f} m; events {events}")


# --- issue 15: a run record on swarm time, with no rejects, and refusals that say why ---------------------
ROVERS2 = Path(__file__).resolve().parent / "rovers2.toml"
LATE_GPS = ["--standin-arg=--gps-delay-s=6", "--standin-arg=--origin-delay-s=6.5", "--standin-arg=--ekf-delay-s=7"]
"""Stand-ins that, like SITL, stream GLOBAL_POSITION_INT at lat = lon = 0 until their GPS fix (issue 12, item 8)."""


class BusTap:
    """Every sample of one swarm on the launcher's router, with its arrival (wall clock), on Zenoh's thread."""

    def __init__(self, router: str, name: str) -> None:
        from swarm.proc.common import router_endpoint
        from swarm.transport.session import client_config, open_session

        host, port = router_endpoint(router)
        self._cm = open_session(client_config(port, host))
        self.session = self._cm.__enter__()
        self.samples: list[tuple[float, str, bytes]] = []
        self._sub = self.session.declare_subscriber(f"swarm/{name}/**", self._on)

    def _on(self, sample) -> None:
        self.samples.append((time.time(), str(sample.key_expr), bytes(sample.payload.to_bytes())))

    def close(self) -> None:
        self._sub.undeclare()
        self._cm.__exit__(None, None, None)


def _clock_offsets(samples, epoch: float) -> dict[str, list[float]]:
    """Per message kind: (swarm time at arrival − t_s) of each sample (≥ 0 by the transport's delay)."""
    from swarm.transport.codec import decode_any
    from swarm.transport.messages import AgentState, Pose, ReferenceState, Sensing

    kinds = {Pose: "pose", Sensing: "sensing", ReferenceState: "reference", AgentState: "state"}
    out: dict[str, list[float]] = {k: [] for k in kinds.values()}
    for arrived, _key, payload in samples:
        msg = decode_any(payload)
        kind = kinds.get(type(msg))
        if kind is not None:
            out[kind].append((arrived - epoch) - msg.t_s)
    return out


def run_and_check_record(run_dir: Path, extra: list[str], duration_s: float, *, up_timeout_s: float, homes) -> dict:
    """Run ``swarm sitl up --config rovers2.toml`` to the end and check the run record, the clocks and
    the reject counters (shared by the stand-in and the real-SITL test); the summary."""
    from statistics import median

    import numpy as np

    process = start_launcher(run_dir, *extra, "--duration", f"{duration_s:g}", config=ROVERS2)
    tap = None
    try:
        deadline = time.monotonic() + UP_TIMEOUT_S
        while not (run_dir / "router.txt").is_file():  # written once the router listens, before any vehicle
            if process.poll() is not None:
                raise AssertionError(f"the launcher exited {process.returncode} before its router listened: {process.stderr.read()[-3000:]}")
            assert time.monotonic() < deadline, "no router.txt"
            time.sleep(0.05)
        tap = BusTap((run_dir / "router.txt").read_text().strip(), "rovers2")
        up = read_event(process, "up", up_timeout_s)
        down = read_event(process, "down", duration_s + 120.0)
        process.wait(30)
    finally:
        if tap is not None:
            tap.close()
        if process.poll() is None:
            process.kill()
            process.wait(10)
    assert process.returncode == 0, process.stderr.read()[-3000:] if process.stderr else ""
    epoch = up["epoch"]
    # --- clocks: nothing swarm-timed before t = 0, and every kind on the swarm's epoch
    early = [key for arrived, key, _ in tap.samples if arrived < epoch and ("/pose" in key or "/sensing" in key)]
    assert not early, f"published before the epoch: {early[:5]}"
    offsets = _clock_offsets([s for s in tap.samples if epoch + 2.0 <= s[0] <= epoch + duration_s - 2.0], epoch)
    assert all(len(v) > 20 for v in offsets.values()), {k: len(v) for k, v in offsets.items()}
    medians = {k: median(v) for k, v in offsets.items()}
    tick = 1.0 / 20.0
    assert all(-0.02 <= m <= 2 * tick for m in medians.values()), medians  # swarm time at arrival, less the transport
    assert max(medians.values()) - min(medians.values()) <= 2 * tick, medians
    worst = {k: (min(v), max(v)) for k, v in offsets.items()}
    assert all(lo > -0.05 and hi < 1.0 for lo, hi in worst.values()), worst  # no message on another time base
    print("\nclock offsets (arrival − t_s) median/min/max ms: "
          + ", ".join(f"{k} {1e3 * medians[k]:.1f}/{1e3 * lo:.1f}/{1e3 * hi:.1f}" for k, (lo, hi) in worst.items()))
    # --- the run directory of `swarm run`
    for name in ("config.toml", "config.resolved.json", "trajectories.npz", "summary.json", "run.mcap",
                 "trajectories.png", "error.png", "inputs.png", "launch.json", "pids.json"):
        assert (run_dir / name).is_file(), name
    s = json.loads((run_dir / "summary.json").read_text())
    assert down["summary"]["final_error_m"] == s["final_error_m"]
    assert s["scenario"] == "rovers2" and s["failure"] is None and s["diverged"] is False
    assert isinstance(s["final_error_m"], float) and s["final_error_m"] < 5.0
    assert s["bounds_respected"] is True and s["v_bounds"] == [-1.0, 1.0]
    assert s["max_abs_v_m_s"] > 0.1  # the rovers were driven
    assert s["recording"]["epoch_ns"] == round(epoch * 1e9)
    z = np.load(run_dir / "trajectories.npz")
    t = z["t"]
    assert t[0] == 0.0 and np.allclose(np.diff(t), 0.1) and duration_s - 1.0 <= t[-1] <= duration_s + 1e-9, (t[:3], t[-3:])
    assert z["r"].shape == (len(t), 1, 2, 2) and np.isfinite(z["r"]).all()
    assert np.abs(z["r"][0, 0] - np.asarray(homes)).max() < 0.5, z["r"][0, 0]  # the homes, in the anchored plane
    assert z["error"][0, 0] > 2.0 and z["error"][-1, 0] < z["error"][0, 0]  # the formation forms
    # --- every reject counter is 0, and the vehicles' pre-fix zeros did reach the gateways (and were dropped)
    msgs = s["messages"]
    assert msgs["total"]["rejects"] == {} and msgs["total"]["recorder_rejects"] == {}, msgs["total"]
    gws = msgs["gateways"]
    assert set(gws) == {"1", "2"}
    for k, g in gws.items():
        assert {c: n for c, n in g.items() if c.startswith("reject_") and n} == {}, (k, g)
        assert g["commands_rejected"] == 0 and g["commands_forwarded"] > 100 and g["setpoints_sent"] > 100
        assert g["poses_without_location"] > 0, "the vehicle's pre-fix zeros did not reach the gateway"
        assert g["latency_samples"] > 0
    assert all(a["rejects"] == {} for a in msgs["per_agent"].values()), msgs["per_agent"]
    # --- run.mcap carries each gateway's telemetry (its last Status counters) on /log
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(run_dir / "run.mcap", "rb") as f:
        logs = [d for _, _, _, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/log"])]
    for k, g in gws.items():
        line = next(m.message for m in logs if m.name == f"gateway/{k}")
        assert f"setpoints_sent {g['setpoints_sent']}" in line and f"commands_forwarded {g['commands_forwarded']}" in line, line
    return s


@pytest.mark.processes
def test_standin_sitl_up_records_the_run_on_swarm_time_with_no_rejects(tmp_path):
    """`swarm sitl up` leaves `swarm run`'s run directory (issue 15, item 2); every Pose, Sensing,
    ReferenceState and AgentState is stamped on the swarm's epoch (issue 12, item 7: the gateways got
    it on stdin, and published nothing before it); and no process rejects anything, although the
    stand-ins stream lat = lon = 0 before their GPS fix, as SITL does (issue 12, item 8)."""
    extra = ["--standin", "--base-port", "0", "--lead", "8", "--ready-timeout", "150", *LATE_GPS]
    run_and_check_record(tmp_path / "run", extra, 25.0, up_timeout_s=240.0, homes=[[-5.0, -3.0], [5.0, -3.0]])


@pytest.mark.processes
def test_a_refused_arm_stops_the_launch_with_ardupilots_reason(tmp_path):
    """An uncalibrated IMU: the gateway's error, the launcher's output and summary.json say why, in
    ArduPilot's words (issue 15, item 1)."""
    run_dir = tmp_path / "run"
    uncalibrated = [f"--standin-arg=--param=INS_ACCOFFS_{axis}=0" for axis in "XYZ"]
    process = start_launcher(run_dir, "--standin", "--base-port", "0", "--ready-timeout", "150", *uncalibrated, config=ROVERS2)
    try:
        _out, err = process.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    assert process.returncode == 1, err[-3000:]
    assert "refused to arm (MAV_RESULT_FAILED): Arm: 3D Accel calibration needed" in err, err[-3000:]
    s = json.loads((run_dir / "summary.json").read_text())
    assert "Arm: 3D Accel calibration needed" in s["failure"] and s["final_error_m"] is None
    left = [c["name"] for c in json.loads((run_dir / "pids.json").read_text())["children"] if alive(c["pid"])]
    assert not left, left


@pytest.mark.processes
def test_a_secured_standin_launch_runs_over_mutual_tls(tmp_path):
    """[runtime.security] on: the launcher makes a CA and every certificate in RUN/keys; router,
    gateways, reference and agents come up over mutual TLS (the "up" event needs the agents'
    liveliness tokens, seen by the launcher's recorder client) and a client without a certificate
    cannot connect."""
    from swarm.transport.session import TransportError, client_config, open_session

    config = tmp_path / "rovers5-secured.toml"
    config.write_text(CONFIG.read_text() + "\n[runtime.security]\nenabled = true\n")
    run_dir = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    process = subprocess.Popen([sys.executable, "-m", "swarm", "sitl", "up", "--config", str(config), "--run-dir", str(run_dir),
                                "--json", "--standin", "--count", "2", "--duration", "600", "--base-port", "0", "--lead", "3"],
                               cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        up = read_event(process, "up", UP_TIMEOUT_S)
        assert up["router"].startswith("tls/127.0.0.1:")
        port = int(up["router"].rsplit(":", 1)[1])
        assert {p.name for p in (run_dir / "keys").glob("*.pem")} >= {"ca.pem", "router.rovers5.pem", "gateway-1.rovers5.pem",
                                                                       "agent-2.rovers5.pem", "reference.rovers5.pem"}
        with pytest.raises(TransportError), open_session(client_config(port, connect_timeout_ms=2000)):
            pass
        pids = up["pids"]
    except BaseException:
        process.kill()
        raise
    stop_and_check(process, pids, run_dir, "sigint")
    assert '"event": "controlling"' in (run_dir / "logs" / "gateway-1.log").read_text()
