"""Throttled: a flood of one warning becomes a few lines and a count."""

import pytest

from cellctl.runtime.hmi.ratelog import Throttled


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def make(burst=3, interval=60.0):
    lines, clock = [], Clock()
    return Throttled(lambda msg, **kw: lines.append((msg, kw)), "summary", burst=burst, interval=interval,
                     clock=clock), lines, clock


def test_the_first_of_a_window_are_logged_the_rest_counted_then_summed_up():
    log, lines, clock = make()
    for i in range(1000):
        log("refused", n=i)
    assert lines == [("refused", {"n": 0}), ("refused", {"n": 1}), ("refused", {"n": 2})]
    assert log.total == 1000
    clock.t += 59.9
    log.tick()
    assert len(lines) == 3, "no summary before the interval is over"
    clock.t += 0.2
    log.tick()
    assert lines[3] == ("summary", {"not_logged": 997, "interval_s": 60.1, "total": 1000, "last_n": 999})
    log.tick()
    assert len(lines) == 4, "one summary per window"
    log("refused", n=1000)  # a new window: logged again
    assert lines[4] == ("refused", {"n": 1000}) and log.total == 1001


def test_the_summary_comes_with_the_next_event_too_and_not_after_a_quiet_window():
    log, lines, clock = make(burst=1, interval=10.0)
    log("refused", n=0)
    log("refused", n=1)
    clock.t += 11
    log("refused", n=2)
    assert [m for m, _ in lines] == ["refused", "summary", "refused"]
    assert lines[1][1]["not_logged"] == 1
    clock.t += 11
    log.tick()
    assert len(lines) == 3, "nothing was suppressed in the last window: no summary"


def test_a_lines_count_is_bounded_whatever_the_rate():
    log, lines, clock = make(burst=10, interval=60.0)
    for _minute in range(30):
        for _ in range(5000):
            log("refused")
            clock.t += 60.0 / 5000
    clock.t += 60.0
    log.tick()
    assert log.total == 150_000
    assert len(lines) <= 30 * 11 + 1
    assert sum(kw.get("not_logged", 0) for m, kw in lines if m == "summary") + \
        sum(1 for m, _ in lines if m == "refused") == 150_000


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        Throttled(print, "s", interval=0)
