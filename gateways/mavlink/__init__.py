"""The MAVLink gateway to ArduPilot Rover, and a stand-in ArduPilot Rover that speaks the same bytes.

| module       | what it holds                                                                    |
|--------------|----------------------------------------------------------------------------------|
| ``convert``  | pure conversions at the edge: (v, ω) ↔ body velocity + NED yaw rate, yaw ↔ ψ,     |
|              | geodetic ↔ local east/north about an anchor, the setpoint type masks             |
| ``link``     | the blocking pymavlink connection in its own thread, with reconnect and back-off |
| ``gateway``  | the asyncio component: preflight, GUIDED + arm on request, setpoint streaming,   |
|              | failsafes, telemetry as poses, statistics                                        |
| ``standin``  | a stand-in ArduPilot Rover process (``python -m gateways.mavlink.standin``)      |

Frames: the controller works in a local east/north plane with headings ψ counter-clockwise from east
and turn rates ω counter-clockwise; ArduPilot works in NED with yaw clockwise from north. Everything
is converted once, in ``convert``. See ``docs/mavlink.md``.
"""
