"""Pacer: fixed-rate deadlines for the real-time loops (swarm.proc.common)."""

import asyncio
import time

from swarm.proc.common import Pacer


def test_pacer_keeps_the_rate_counts_missed_periods_and_stops():
    async def main():
        stop = asyncio.Event()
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
