"""The live view: a Foxglove WebSocket client (the `websockets` package) receives and decodes the
channels a running process swarm serves (subprotocol foxglove.sdk.v1: advertise, subscribe, binary frames)."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from record_helpers import CONFIGS, ROOT, npz

from swarm.errors import ConfigError
from swarm.record import channels as chn
from swarm.record.live import parse_live

pytestmark = pytest.mark.processes

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk 0.30 speaks this successor of foxglove.websocket.v1 (same framing)
MESSAGE_DATA, TIME = 0x01, 0x02

# `swarm run CONFIG --clock lockstep --duration D --live 127.0.0.1:0` (the CLI flag is wired by the lead;
# this is what it calls)
LAUNCH = """
import asyncio, sys
from pathlib import Path
from swarm.proc.common import load
from swarm.proc.launcher import Launcher
config, duration, out = sys.argv[1], float(sys.argv[2]), Path(sys.argv[3])
launcher = Launcher(load(config, None, duration, []), config, [], out, clock="lockstep", duration=duration,
                    live="127.0.0.1:0")
asyncio.run(launcher.run())
"""


def protobuf_class(name: str, schema_b64: str):
    """The message class of ``name`` from an advertised protobuf schema (a base64 FileDescriptorSet)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


async def watch(url: str, topics: list[str], want: int, timeout_s: float) -> tuple[dict, dict, list[int]]:
    """Subscribe to ``topics``; collect ``want`` messages of each (or fail after ``timeout_s``).
    Returns (advertised channels by topic, decoded messages by topic as (log time, message), times broadcast)."""
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[str, dict] = {}
        got: dict[str, list] = {t: [] for t in topics}
        times: list[int] = []
        decoders: dict[int, tuple[str, object]] = {}
        async with asyncio.timeout(timeout_s):
            while not all(len(v) >= want for v in got.values()):
                frame = await ws.recv()
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "serverInfo":
                        assert "time" in msg["capabilities"]
                    if msg["op"] == "advertise":
                        for c in msg["channels"]:
                            channels[c["topic"]] = c
                        subs = []
                        for sid, t in enumerate(topics, start=1):
                            if t in channels and sid not in decoders:
                                c = channels[t]
                                dec = (protobuf_class(c["schemaName"], c["schema"]).FromString if c["encoding"] == "protobuf" else json.loads)
                                decoders[sid] = (t, dec)
                                subs.append({"id": sid, "channelId": c["id"]})
                        if subs:
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                if frame[0] == MESSAGE_DATA:
                    sid, log_time = struct.unpack_from("<IQ", frame, 1)
                    topic, dec = decoders[sid]
                    got[topic].append((log_time, dec(frame[13:])))
                elif frame[0] == TIME:
                    times.append(struct.unpack_from("<Q", frame, 1)[0])
        return channels, got, times


def live_url(proc: subprocess.Popen, out, timeout_s: float) -> str:
    """The live view's URL from RUN_DIR/live.txt, once the launcher has written it."""
    deadline = time.monotonic() + timeout_s
    while not (out / "live.txt").exists() or not (out / "live.txt").read_text().strip():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "no live.txt"
        time.sleep(0.05)  # a poll interval, not a wait for an outcome
    url = (out / "live.txt").read_text().strip()
    assert url.startswith("ws://127.0.0.1:")
    return url


def test_live_view_serves_the_running_swarm(tmp_path, reap):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH, str(CONFIGS / "sim1_natural_tracking.toml"), "20", str(out)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    reap.append(proc)
    url = live_url(proc, out, 120.0)
    topics = [chn.TF, chn.ROVERS_STATE, chn.METRICS, chn.GRAPH_SCENE]
    channels, got, times = asyncio.run(watch(url, topics, want=5, timeout_s=120))
    assert channels[chn.TF]["schemaName"] == "foxglove.FrameTransforms" and channels[chn.TF]["encoding"] == "protobuf"
    assert channels[chn.METRICS]["schemaName"] == "swarm.Metrics" and channels[chn.METRICS]["encoding"] == "json"
    assert set(channels) >= {chn.ROVERS_SCENE, chn.FORMATION_SCENE, chn.REFERENCE_POSE, chn.REFERENCE_STATE, chn.LOG}
    assert proc.wait(300) == 0, proc.stderr.read()
    # what arrived live is what the run recorded: the poses of the same instants, on the swarm's time base
    z = npz(out)
    epoch_ns = json.loads((out / "summary.json").read_text())["recording"]["epoch_ns"]
    rows = got[chn.ROVERS_STATE]
    assert [ns for ns, _ in rows] == sorted(ns for ns, _ in rows)
    for ns, row in rows:
        assert ns == epoch_ns + round(row["t_s"] * 1e9)
        a = int(np.flatnonzero(np.isclose(z["t"], row["t_s"], rtol=0, atol=1e-9))[0])
        assert row["agent"] == [1, 2, 3, 4, 5]
        np.testing.assert_allclose(np.stack((row["x_m"], row["y_m"]), -1), z["r"][a, 0], rtol=1e-12)
        np.testing.assert_allclose(row["psi_rad"], z["psi"][a, 0], rtol=1e-12)
    for ns, tf in got[chn.TF]:
        assert {x.child_frame_id for x in tf.transforms} == {f"rover_{k}" for k in range(1, 6)} | {"reference"}
        a = int(np.flatnonzero(np.isclose(z["t"], (ns - epoch_ns) / 1e9, rtol=0, atol=1e-9))[0])
        rover3 = next(x for x in tf.transforms if x.child_frame_id == "rover_3")
        np.testing.assert_allclose((rover3.translation.x, rover3.translation.y), z["r"][a, 0, 2], rtol=1e-12)
    for _, m in got[chn.METRICS]:
        assert m["v_max_m_s"] == 2.0 and m["error_m"] > 0
    assert all(m.entities[0].id == "neighbours" for _, m in got[chn.GRAPH_SCENE])
    assert times and times == sorted(times) and times[0] >= epoch_ns


def test_a_busy_port_is_a_config_error():
    import foxglove

    from swarm.proc.common import load
    from swarm.record.live import LiveView

    busy = foxglove.start_server(host="127.0.0.1", port=0, context=foxglove.Context())
    try:
        with pytest.raises(ConfigError, match="cannot listen"):
            LiveView(load(str(CONFIGS / "sim1_natural_tracking.toml"), None, 5.0, []), "lockstep", 0.0, "127.0.0.1", busy.port)
    finally:
        busy.stop()


def test_parse_live():
    assert parse_live(None) == ("127.0.0.1", 8765)
    assert parse_live("9000") == ("127.0.0.1", 9000)
    assert parse_live("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_live("[::1]:8765") == ("::1", 8765)
    for bad in ("host:", "x:y", "127.0.0.1:70000", ":80"):
        with pytest.raises(ConfigError, match="--live"):
            parse_live(bad)


def test_sitl_up_serves_the_rovers_live(tmp_path, reap):
    """`swarm sitl up --live` on two stand-in rovers: from t = 0 the rovers' channels are served while
    they drive, and what arrived live is what the run directory recorded (trajectories.npz from the
    vehicles' poses)."""
    rovers2 = ROOT / "tests" / "gateways" / "rovers2.toml"
    out = tmp_path / "sitl"
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "sitl", "up", "--config", str(rovers2), "--standin", "--base-port", "0",
                             "--run-dir", str(out), "--duration", "15", "--lead", "3", "--live", "127.0.0.1:0", "--json"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    reap.append(proc)
    url = live_url(proc, out, 240.0)
    channels, got, _times = asyncio.run(watch(url, [chn.TF, chn.ROVERS_STATE], want=5, timeout_s=120))
    assert channels[chn.TF]["schemaName"] == "foxglove.FrameTransforms"
    assert proc.wait(300) == 0, proc.stderr.read()[-3000:]
    z = npz(out)
    epoch_ns = json.loads((out / "summary.json").read_text())["recording"]["epoch_ns"]
    for ns, row in got[chn.ROVERS_STATE]:
        assert ns == epoch_ns + round(row["t_s"] * 1e9)
        a = int(np.flatnonzero(np.isclose(z["t"], row["t_s"], rtol=0, atol=1e-9))[0])
        assert row["agent"] == [1, 2]
        np.testing.assert_allclose(np.stack((row["x_m"], row["y_m"]), -1), z["r"][a, 0], rtol=1e-9)
