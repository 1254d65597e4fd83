"""Pacer: fixed-rate deadlines for the real-time loops (swarm.proc.common)."""

import asyncio
import time

from swarm.proc.common import Pacer, StopEvent


def test_pacer_keeps_the_rate_counts_missed_periods_and_stops():
    async def main():
        stop = StopEvent()
        pacer = Pacer(0.01, stop)
        t0 = time.monotonic()
        assert [await pacer.wait() for _ in range(5)] == [0] * 5
        assert time.monotonic() - t0 >= 0.05 - 1e-3  # five deadlines 10 ms apart
        time.sleep(0.055)  # a stall of five-plus periods on the loop
        missed = await pacer.wait()
        assert missed is not None and missed >= 4
        assert abs(pacer.deadline - time.monotonic()) < 0.01  # re-anchored at now: no burst of catch-up ticks
        stop.set()
        assert await pacer.wait() is None

    asyncio.run(main())


def test_stop_event_sleep_times_out_or_wakes_at_once_when_set():
    async def main():
        stop = StopEvent()
        t0 = time.monotonic()
        assert await stop.sleep(0.02) is False
        assert time.monotonic() - t0 >= 0.02 - 1e-3
        assert await stop.sleep(-1.0) is False  # a deadline already past: just yields
        sleeper = asyncio.ensure_future(stop.sleep(60.0))
        await asyncio.sleep(0)  # the sleeper is now waiting
        stop.set()
        assert await asyncio.wait_for(sleeper, 5.0) is True  # woken by set(), not by its 60 s timer
        assert not stop._sleepers  # nothing left behind
        assert await stop.sleep(60.0) is True  # already set: returns at once
        assert stop.is_set() and await asyncio.wait_for(stop.wait(), 1.0)  # still an asyncio.Event

    asyncio.run(main())
