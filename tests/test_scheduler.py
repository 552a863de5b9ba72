"""The schedulers on a simulated clock: deadlines, skipped ticks and reception under overload."""

import can

from tcc_shared.node.scheduler import RealtimeScheduler


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class SlowNode:
    """Each tick costs ``cost`` s of (simulated) time; records what it received and when it ticked."""

    def __init__(self, clock: FakeClock, cost: float) -> None:
        self.clock, self.cost = clock, cost
        self.received: list[int] = []
        self.ticks: list[float] = []
        self.overruns = 0

    def on_frame(self, msg: can.Message, now: float) -> None:
        self.received.append(msg.arbitration_id)

    def tick(self, now: float) -> list[can.Message]:
        self.ticks.append(now)
        self.clock.t += self.cost
        return []

    def report_bus_error(self, now: float) -> None:
        pass

    def report_overruns(self, missed: int) -> None:
        self.overruns += missed


class QueuedBus:
    """A bus whose frames are already queued; a blocking ``recv`` on an empty queue lets the clock run."""

    def __init__(self, clock: FakeClock, frames: int) -> None:
        self.clock = clock
        self.queue = [can.Message(arbitration_id=i + 1, data=b"", is_extended_id=False) for i in range(frames)]

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.queue:
            return self.queue.pop(0)
        self.clock.t += max(timeout or 0.0, 1e-6)  # a real recv never returns in zero time
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


class FailingBus(QueuedBus):
    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.clock.t += max(timeout or 0.0, 1e-6)
        raise can.CanOperationError("interface went away")


def _run(cost: float, frames: int) -> tuple[SlowNode, RealtimeScheduler]:
    clock = FakeClock()
    node = SlowNode(clock, cost)
    sched = RealtimeScheduler(QueuedBus(clock, frames), node, period=1e-3, clock=clock)  # type: ignore[arg-type]
    sched.run(duration=0.02)
    return node, sched


def test_an_overrunning_node_still_receives_its_input():
    # every tick takes 2.5 periods, so the loop never waits: the frames must be read before a tick anyway
    node, sched = _run(cost=2.5e-3, frames=5)
    assert node.received == [1, 2, 3, 4, 5]
    assert len(node.ticks) == 8  # ticks at 0, 2.5, 5, ... 17.5 ms
    # deadlines at 0, 1, ... 17 ms: 8 ran, the other 10 were skipped and counted, not run in a burst
    assert sched.stats.missed == node.overruns == 10
    gaps = [b - a for a, b in zip(node.ticks, node.ticks[1:], strict=False)]
    assert all(2.5e-3 - 1e-9 <= g < 2.51e-3 for g in gaps)  # back to back: no catch-up burst


def test_a_fast_node_ticks_every_period_without_misses():
    node, sched = _run(cost=0.2e-3, frames=3)
    assert node.received == [1, 2, 3]
    assert sched.stats.missed == 0
    assert len(node.ticks) == 20


def test_a_failing_receive_is_reported_and_the_loop_keeps_ticking():
    clock = FakeClock()
    node = SlowNode(clock, 0.1e-3)
    errors = []
    node.report_bus_error = errors.append  # type: ignore[method-assign]
    sched = RealtimeScheduler(FailingBus(clock, 0), node, period=1e-3, clock=clock)  # type: ignore[arg-type]
    sched.run(duration=0.01)
    assert len(node.ticks) == 10 and len(errors) >= 9


def test_lockstep_emulator_judges_tcu_gone_from_the_tcus_own_frames(contract):
    """After its TCU stops, other traffic on the bus must not keep the emulator waiting each tick."""
    import threading

    from plant_emulator.cli import run_lockstep
    from plant_emulator.scenario import load_scenario
    from plant_emulator.service import EmulatorConfig, EmulatorCore
    from tcc_shared.contract.codec import Transmitter

    channel = "lockstep-gone"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    emu = EmulatorCore(EmulatorConfig(scenario=load_scenario("cruise", 0.06)), contract)
    tx = Transmitter(contract, ["TCC_COMMAND", "TCU_STATUS"])
    speed_id = contract.spec("SPEED_SENSORS").frame_id
    done = threading.Event()

    def fake_tcu() -> None:
        """Answers the first 10 sensor frames with a command, then leaves; a third node keeps talking."""
        answered = 0
        peer.send(tx.frame("TCU_STATUS", {}))
        while not done.is_set():
            m = peer.recv(timeout=0.05)
            if m is None or m.arbitration_id != speed_id:
                continue
            if answered < 10:
                peer.send(tx.frame("TCC_COMMAND", {"TccMode": 0, "ClutchPressureCmd": 0.0}))
                answered += 1
            else:
                peer.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))

    t = threading.Thread(target=fake_tcu, daemon=True)
    t.start()
    try:
        ticks, late = run_lockstep(emu_bus, emu, contract, timeout=0.3, listeners=[], first_timeout=10.0)
    finally:
        done.set()
        t.join(timeout=5)
        emu_bus.shutdown()
        peer.shutdown()
    assert ticks == 60
    assert late == 1  # waited once for the missing command, then played out the scenario without the TCU
