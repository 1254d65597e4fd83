"""Endpoint parsing and back-off of the link thread (gateways/mavlink/link.py)."""

from __future__ import annotations

import random

import pytest

from gateways.mavlink.link import LinkEndpoint, backoff_delay_s
from swarm.errors import ConfigError


@pytest.mark.parametrize(
    "text, expected",
    [
        ("tcp:127.0.0.1:5760", LinkEndpoint("tcp", "127.0.0.1", 5760)),
        ("udp:127.0.0.1:14550", LinkEndpoint("udpin", "127.0.0.1", 14550)),  # pymavlink's legacy udp: binds
        ("udpin:0.0.0.0:14550", LinkEndpoint("udpin", "0.0.0.0", 14550)),
        ("udpout:10.0.0.2:14550", LinkEndpoint("udpout", "10.0.0.2", 14550)),
        ("/dev/ttyUSB0,57600", LinkEndpoint("serial", device="/dev/ttyUSB0", baud=57600)),
        ("serial:/dev/ttyACM0:115200", LinkEndpoint("serial", device="/dev/ttyACM0", baud=115200)),
    ],
)
def test_endpoints_parse(text, expected):
    assert LinkEndpoint.parse(text) == expected


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "non-empty"),
        ("tcp:127.0.0.1", "HOST:PORT"),
        ("tcp:127.0.0.1:http", "integer"),
        ("udpout:127.0.0.1:70000", r"\[1, 65535\]"),
        ("/dev/ttyUSB0", "unknown endpoint"),
        ("/dev/ttyUSB0,fast", "baud"),
        ("/dev/ttyUSB0,-9600", "positive"),
    ],
)
def test_bad_endpoints_are_rejected_naming_the_field(text, message):
    with pytest.raises(ConfigError, match=message) as info:
        LinkEndpoint.parse(text, field="$.endpoint")
    assert info.value.field == "$.endpoint"


def test_backoff_doubles_with_jitter_and_is_capped():
    rng = random.Random(3)
    for failures in range(1, 12):
        base = min(2.0, 0.1 * 2 ** (failures - 1))
        for _ in range(50):
            delay = backoff_delay_s(failures, 0.1, 2.0, rng)
            assert 0.5 * base <= delay <= base
    assert backoff_delay_s(0, 0.1, 2.0, rng) == 0.0
    delays = [backoff_delay_s(n, 0.1, 5.0, random.Random(n)) for n in range(1, 6)]
    assert delays == sorted(delays)  # the jitter band of each step lies above the previous one's
