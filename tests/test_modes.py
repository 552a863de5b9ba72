"""The mode state machine on its own (tcu/modes.py): every transition, fail-safe latching, time passed in."""

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tcu.modes import Action, ModeMachine, TccState

OPEN, ENGAGING, SLIP, FAIL_SAFE = TccState.OPEN, TccState.ENGAGING, TccState.SLIP, TccState.FAIL_SAFE
RT = 0.1  # recovery_time, s

STEP_TRANSITIONS = {
    (OPEN, OPEN): Action.RELEASE,
    (OPEN, ENGAGING): Action.START,
    (ENGAGING, ENGAGING): Action.ENGAGE,
    (ENGAGING, OPEN): Action.RELEASE,
    (ENGAGING, FAIL_SAFE): Action.TRIP,
    (SLIP, SLIP): Action.CONTROL,
    (SLIP, OPEN): Action.RELEASE,
    (SLIP, FAIL_SAFE): Action.TRIP,
    (FAIL_SAFE, FAIL_SAFE): Action.RELEASE,
    (FAIL_SAFE, OPEN): Action.RELEASE,
}
"""Every (before, after) a tick may make, with the action it returns; nothing else is allowed."""

EVENT_TRANSITIONS = {
    "hand_over": {ENGAGING: SLIP},
    "controller_fault": {SLIP: FAIL_SAFE},
    "output_gap": {ENGAGING: OPEN, SLIP: OPEN},
}
"""The events besides the tick: the states each one leaves (every other state stays put)."""


def healthy_machine(now=0.0):
    """A machine whose inputs have been healthy for recovery_time at ``now + RT``."""
    m = ModeMachine(RT)
    m.step(now, False, False)
    return m


def in_state(state):
    """A machine in ``state`` at t = 1 s (healthy since 0)."""
    m = healthy_machine()
    if state is OPEN:
        m.step(1.0, False, False)
        return m
    assert m.step(1.0, False, True) is Action.START
    if state is SLIP:
        m.hand_over()
    elif state is FAIL_SAFE:
        assert m.step(1.0, True, True) is Action.TRIP
    assert m.state is state
    return m


# -- every transition -------------------------------------------------------------------------------------
def test_open_engages_only_when_enabled_and_healthy_for_recovery_time():
    m = ModeMachine(RT)
    assert m.state is OPEN
    assert m.step(0.0, False, True) is Action.RELEASE  # healthy since now, not for recovery_time yet
    assert m.step(RT / 2, False, True) is Action.RELEASE and m.state is OPEN
    assert m.step(RT, False, False) is Action.RELEASE and m.state is OPEN  # healthy, but not enabled
    assert m.step(RT, False, True) is Action.START and m.state is ENGAGING


def test_a_failsafe_cause_in_open_blocks_engagement_without_entering_failsafe():
    m = healthy_machine()
    assert m.step(1.0, True, True) is Action.RELEASE and m.state is OPEN
    assert m.step(1.0 + RT / 2, False, True) is Action.RELEASE and m.state is OPEN  # the timer restarted
    assert m.step(1.0 + 1.5 * RT, False, True) is Action.START


def test_engaging_hands_over_to_slip_and_each_mode_has_its_action():
    m = in_state(ENGAGING)
    assert m.step(1.001, False, True) is Action.ENGAGE and m.state is ENGAGING
    m.hand_over()
    assert m.state is SLIP
    assert m.step(1.002, False, True) is Action.CONTROL and m.state is SLIP


@pytest.mark.parametrize("state", [ENGAGING, SLIP])
def test_disable_releases_to_open(state):
    m = in_state(state)
    assert m.step(1.5, False, False) is Action.RELEASE and m.state is OPEN


@pytest.mark.parametrize("state", [ENGAGING, SLIP])
def test_a_failsafe_cause_trips_engaging_and_slip(state):
    m = in_state(state)
    assert m.step(1.5, True, True) is Action.TRIP and m.state is FAIL_SAFE


def test_controller_fault_trips_slip_only():
    for state in (OPEN, ENGAGING, FAIL_SAFE):
        m = in_state(state)
        assert m.controller_fault() is False and m.state is state
    m = in_state(SLIP)
    assert m.controller_fault() is True and m.state is FAIL_SAFE


def test_hand_over_is_ignored_outside_engaging():
    for state in (OPEN, SLIP, FAIL_SAFE):
        m = in_state(state)
        m.hand_over()
        assert m.state is state


@pytest.mark.parametrize("state", [ENGAGING, SLIP])
def test_an_output_gap_opens_and_restarts_the_recovery_timer(state):
    m = in_state(state)
    m.output_gap()
    assert m.state is OPEN
    assert m.step(1.5, False, True) is Action.RELEASE  # healthy since 1.5 only
    assert m.step(1.5 + RT, False, True) is Action.START


def test_an_output_gap_keeps_failsafe():
    m = in_state(FAIL_SAFE)
    m.output_gap()
    assert m.state is FAIL_SAFE


def test_failsafe_returns_to_open_after_recovery_time_without_a_cause_and_then_reengages():
    m = in_state(FAIL_SAFE)
    assert m.step(1.0 + RT, True, True) is Action.RELEASE and m.state is FAIL_SAFE  # cause still there
    assert m.step(2.0, False, True) is Action.RELEASE and m.state is FAIL_SAFE  # healthy since 2.0
    assert m.step(2.0 + RT / 2, False, True) is Action.RELEASE and m.state is FAIL_SAFE
    assert m.step(2.0 + RT / 2 + 1e-3, True, True) is Action.RELEASE and m.state is FAIL_SAFE  # restarts
    assert m.step(2.1, False, True) is Action.RELEASE and m.state is FAIL_SAFE
    assert m.step(2.1 + RT, False, True) is Action.RELEASE and m.state is OPEN  # the tick that leaves releases
    assert m.step(2.1 + RT, False, True) is Action.START  # healthy still: OPEN engages on the next tick


def test_stop_and_reset_open_from_any_state():
    for state in (OPEN, ENGAGING, SLIP, FAIL_SAFE):
        m = in_state(state)
        m.stop()
        assert m.state is OPEN
        m = in_state(state)
        m.reset()
        assert m.state is OPEN and not m.healthy(1e9)


# -- properties over random event sequences ---------------------------------------------------------------
EVENTS = st.one_of(
    st.tuples(st.just("step"), st.integers(0, 80), st.booleans(), st.booleans()),  # (ms later, cause, enabled)
    st.tuples(st.sampled_from(sorted(EVENT_TRANSITIONS)), st.just(0), st.just(False), st.just(False)),
)


def replay(events, t0_ms=0, machine=None):
    """Feed ``events`` (times on a 1 ms grid from ``t0_ms``); return [(event, before, after, action, now)]."""
    m = machine or ModeMachine(RT)
    k, log = t0_ms, []
    for name, later_ms, cause, enabled in events:
        before = m.state
        if name == "step":
            k += later_ms
            action = m.step(k * 1e-3, cause, enabled)
        else:
            action = getattr(m, name)()
        log.append(((name, cause, enabled), before, m.state, action, k * 1e-3))
    return log


@settings(max_examples=300, deadline=None)
@given(st.lists(EVENTS, max_size=120))
def test_every_transition_is_a_documented_one(events):
    for (name, cause, _enabled), before, after, action, _now in replay(events):
        assert after in (OPEN, ENGAGING, SLIP, FAIL_SAFE)
        if name == "step":
            assert STEP_TRANSITIONS[(before, after)] is action
            assert (action is Action.TRIP) == (cause and before in (ENGAGING, SLIP))
        else:
            assert after is EVENT_TRANSITIONS[name].get(before, before)
            if name == "controller_fault":
                assert action is (before is SLIP)


@settings(max_examples=300, deadline=None)
@given(st.lists(EVENTS, max_size=120))
def test_failsafe_latches_until_recovery_time_without_a_cause(events):
    clean_since = None  # the first tick without a cause since the last cause (or output gap)
    for (name, cause, _enabled), before, after, _action, now in replay(events):
        if name == "output_gap" or (name == "step" and cause):
            clean_since = None
        elif name == "step" and clean_since is None:
            clean_since = now
        if before is FAIL_SAFE and after is not FAIL_SAFE:
            assert name == "step" and after is OPEN  # the only way out
            assert clean_since is not None and now - clean_since >= RT - 1e-9
        if before is FAIL_SAFE and name == "step" and not cause and clean_since is not None:
            assert (after is OPEN) == (now - clean_since >= RT - 1e-9)  # and it does leave then


@settings(max_examples=200, deadline=None)
@given(st.lists(EVENTS, max_size=80), st.integers(0, 10_000_000))
def test_time_is_an_argument_only(events, offset_ms):
    """The same inputs at shifted times give the same transitions: only the time passed in matters."""
    here = [(e, b, a, act) for e, b, a, act, _ in replay(events)]
    later = [(e, b, a, act) for e, b, a, act, _ in replay(events, t0_ms=offset_ms)]
    assert here == later


def test_no_clock_is_read(monkeypatch):
    def stop(*_args):
        raise AssertionError("the mode machine read a clock")

    for name in ("time", "monotonic", "perf_counter", "monotonic_ns", "perf_counter_ns", "time_ns"):
        monkeypatch.setattr(time, name, stop)
    log = replay([("step", 0, False, True), ("step", 100, False, True), ("hand_over", 0, False, False)] * 3)
    assert log[-1][2] is SLIP
