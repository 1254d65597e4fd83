"""Samples: the ring buffer behind the Status percentiles (ages at use, tick dt, lateness)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from swarm.proc.common import Samples


def test_empty_samples_report_zero() -> None:
    s = Samples(4)
    assert s.percentile(99) == 0.0 and s.percentiles((50, 99)) == [0.0, 0.0] and s.count == 0


@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=60), st.integers(1, 17), st.integers(1, 25))
def test_percentiles_are_those_of_the_last_samples_kept(xs: list[float], maxlen: int, last: int) -> None:
    s = Samples(maxlen)
    for x in xs:
        s.add(x)
    kept = xs[-maxlen:]
    assert s.count == len(xs)
    assert s.percentiles((0, 50, 99)) == [float(v) for v in np.percentile(kept, (0, 50, 99))]
    recent = kept[-last:]
    assert s.percentile(90, last=last) == float(np.percentile(recent, 90))
