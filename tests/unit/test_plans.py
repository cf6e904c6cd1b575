"""Command plans: the plan a command carries is what the controller itself
would decide on the predicted measurements; the rig latches fresh > newest covering plan >
idle and says what it applied; the controller's state follows what was applied; the node
catches up on samples it was too late for, and holds when the rig idled."""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import numpy as np
import pytest

from ddhcd_rt.control.law import DeltaSigma, Sample
from ddhcd_rt.core.timing import IDLE, MOTOR, PUMP, motor_slot, pump_slot
from ddhcd_rt.runtime.node import PHASES, ControllerNode
from ddhcd_rt.runtime.service import make_controller
from ddhcd_rt.wire import protocol as P
from plant_emulator.model import Plant
from plant_emulator.rig import RigNode

H = 6


@pytest.fixture(scope="module")
def trajectory(params, gains):
    """A controller in closed loop with the plant for 400 samples, and its measurements
    (through the wire's resolution, as the node sees them)."""
    ctl = make_controller(params, gains, None)
    plant = Plant(params)
    codec = P.Codec()
    samples = []
    for k in range(400):
        m = plant.measure()
        d = {f.frame_id: f for f in (codec.decode(codec.pressure(k, m.pressure_piston_pa,
                                                                 m.pressure_rod_pa, 0)),
                                     codec.decode(codec.position(k, m.position_m, 0)))}
        s = Sample(k, d[P.PRESSURE].signals["PressurePiston"] * 1e5,
                   d[P.PRESSURE].signals["PressureRod"] * 1e5,
                   d[P.POSITION].signals["Position"] * 1e-3)
        samples.append(s)
        dec = ctl.step(s)
        plant.set_decision(0, dec.chamber_piston, dec.mode_piston)
        plant.set_decision(1, dec.chamber_rod, dec.mode_rod)
        plant.advance_samples(1)
    return samples


def _run_to(params, gains, samples, k):
    ctl = make_controller(params, gains, None)
    for s in samples[:k + 1]:
        ctl.step(s)
    return ctl


def test_the_plan_is_what_the_controller_decides_when_the_measurements_are_as_predicted(
        params, gains, trajectory):
    ctl = make_controller(params, gains, None)
    twin = make_controller(params, gains, None)   # never asked for a plan
    agree = active = 0
    for s in trajectory[:300]:
        d, d_twin = ctl.step(s), twin.step(s)
        assert d == d_twin                          # planning leaves the state as it was
        if s.k < 20:
            continue
        plan = ctl.plan(H)
        assert len(plan) == H - 1
        ahead = copy.deepcopy(ctl)
        for j, entry in enumerate(plan, start=2):   # the plan's entry for sample k + j
            dj = ahead.step(ahead.predicted_sample())  # ... the measurement as predicted
            assert dj.k == s.k + j
            assert (dj.mode_piston, dj.mode_rod) == entry, (s.k, j)
            agree += 1
            active += entry != (IDLE, IDLE)
    # not a plan of idles: the chambers pump and motor in it
    assert agree == 280 * (H - 1) and active > agree / 4
    assert np.array_equal(ctl.w, twin.w) and ctl.saturated == twin.saturated


def test_a_plan_is_not_the_last_decision_repeated(params, gains, trajectory):
    ctl = _run_to(params, gains, trajectory, 200)
    plans = []
    for s in trajectory[201:260]:
        d = ctl.step(s)
        plans.append([(d.mode_piston, d.mode_rod), *ctl.plan(H)])
    assert any(len(set(p)) > 1 for p in plans)


def test_the_state_follows_the_modes_the_rig_applied(params, gains, trajectory):
    """At sample k the controller assumed its own decision latched; the rig reports
    another (a plan entry, or idle). After ``applied`` the prediction, the decision
    history and the modulators' integrators are those of a controller that had decided
    what was applied."""
    k = 250
    for applied in [(IDLE, IDLE), (PUMP, MOTOR), (MOTOR, PUMP)]:
        ctl = _run_to(params, gains, trajectory, k - 1)
        if tuple(int(x) for x in ctl.ub) == applied:
            continue
        twin = copy.deepcopy(ctl)                       # as if it had decided `applied`
        twin.w[twin._iub], twin.w[twin._iub + 1] = applied
        ctl.step(trajectory[k])
        twin.step(trajectory[k])
        # what went out for k + 1 (fresh, so applied as sent) is the controller's decision
        twin.w[twin._iub], twin.w[twin._iub + 1] = ctl.w[ctl._iub], ctl.w[ctl._iub + 1]
        wrong = np.abs(ctl.w - twin.w).max()
        assert wrong > 0.5                                  # history and v were wrong ...
        ctl.applied(k, applied)
        np.testing.assert_allclose(ctl.w, twin.w, rtol=0, atol=1e-12)   # ... now follow
        assert ctl.hist0 == applied
        ctl.applied(k, applied)                         # said twice: changes nothing more
        np.testing.assert_allclose(ctl.w, twin.w, rtol=0, atol=1e-12)
        for s in trajectory[k + 1:k + 30]:              # and from there on, one controller
            assert ctl.step(s) == twin.step(s)
        np.testing.assert_allclose(ctl.w, twin.w, rtol=0, atol=1e-12)


def test_the_inline_modulator_is_the_delta_sigma_modulator(params, gains, trajectory):
    ctl = make_controller(params, gains, None)
    ref = (DeltaSigma(), DeltaSigma())
    for s in trajectory[:300]:
        d = ctl.step(s)
        assert (d.mode_piston, d.mode_rod) == (ref[0].step(d.u_piston),
                                               ref[1].step(d.u_rod))


# -- the rig's latch ------------------------------------------------------------------------
def _rig(params, fake_bus):
    rig = RigNode(params, fake_bus(), realtime=False, duration_s=1.0)
    calls = []
    real = rig.plant.set_decision
    rig.plant.set_decision = lambda b, ch, m: (calls.append((b, ch, m)), real(b, ch, m))
    return rig, calls


def _cmd(codec, k, mp, mr, counter):
    return codec.valve_cmd(k, mp, mr, counter)


def test_the_rig_latches_fresh_then_the_newest_covering_plan_then_idle(params, fake_bus):
    rig, calls = _rig(params, fake_bus)
    c, n = rig.codec, rig.n
    # a command for sample 10 with a plan for 11..13, then a fresh one for 12 only
    rig._on_frame(_cmd(c, 10, [PUMP, MOTOR, IDLE, PUMP], [IDLE, PUMP, MOTOR, IDLE], 0), 10)
    rig._latch(10)
    assert rig.applied == (PUMP, IDLE, "fresh", 0)
    assert (0, pump_slot(10, n), PUMP) in calls
    rig._latch(11)                                   # no fresh command: entry 1 of 10
    assert rig.applied == (MOTOR, PUMP, "planned", 1)
    assert (0, motor_slot(11, n), MOTOR) in calls and (1, pump_slot(11, n), PUMP) in calls
    rig._on_frame(_cmd(c, 12, [MOTOR, PUMP], [MOTOR, PUMP], 1), 12)
    rig._latch(12)                                   # fresh beats 10's entry 2
    assert rig.applied == (MOTOR, MOTOR, "fresh", 0)
    rig._latch(13)                                   # the newest (12) covers 13: entry 1
    assert rig.applied == (PUMP, PUMP, "planned", 1)
    rig._latch(14)                                   # 12 ends at 13, and it is the newest:
    assert rig.applied == (IDLE, IDLE, "idled", 0)   # 10's plan does not reach 14 either
    s = rig.stats
    assert (s.fresh, dict(s.planned), s.idled, s.missing) == (2, {1: 2}, 1, 3)
    # the report in the next POSITION frame says what was applied
    d = c.decode(c.position(15, 0.1, 0, rig.applied))
    assert P.SOURCE_NAME[int(d.signals["AppliedSource"])] == "idled"


def test_the_rig_takes_what_arrived_by_the_cut_not_what_it_read_by_then(params, fake_bus):
    """In real time a command counts for sample k if it arrived (its receive timestamp)
    by k's cut, as a rig's CAN controller has it in its mailbox: this process reading it
    late (its own stall) does not make it late; one that arrived after the cut waits
    for the next sample, however soon it is read."""
    rig, _ = _rig(params, fake_bus)
    c, bus = rig.codec, rig.bus
    rig._fd = lambda: 3                                  # a bus with a receive queue
    rig.queued = lambda: bool(bus.inbox)
    wall, now = time.time(), time.monotonic()
    cut = now - 10e-3                                    # sample 50's cut: 10 ms ago
    early = _cmd(c, 50, [PUMP], [PUMP], 0)
    early.timestamp = wall - 12e-3                       # arrived 2 ms before it
    after = _cmd(c, 51, [MOTOR], [MOTOR], 1)
    after.timestamp = wall - 5e-3                        # arrived 5 ms after it
    bus.inbox.extend([early, after])
    rig._receive(50, cut, until_command=False)           # read now, 10 ms after the cut
    assert 50 in rig.pending and 51 not in rig.pending
    rig._latch(50)
    assert rig.applied == (PUMP, PUMP, "fresh", 0)
    rig._receive(51, time.monotonic() - 1e-3, until_command=False)
    rig._latch(51)
    assert rig.applied == (MOTOR, MOTOR, "fresh", 0)
    assert rig.stats.late == 0 and not bus.inbox


def test_in_real_time_the_rig_reads_its_mailbox_at_the_cut_not_per_frame(params, fake_bus):
    """A bus with a receive queue (SocketCAN, udp_multicast): the rig sleeps until the
    cut and takes what arrived by then, so a command's send wakes nobody; not one frame
    is read before the cut, and the command that arrived in time is the fresh one."""
    rig, _ = _rig(params, fake_bus)
    c, bus = rig.codec, rig.bus
    rig._fd = lambda: 3                                  # as a socket's bus has
    rig.queued = lambda: bool(bus.inbox)
    reads = []
    real_recv = bus.recv
    bus.recv = lambda timeout=None: (reads.append(time.monotonic()), real_recv(timeout))[1]
    cmd = _cmd(c, 60, [PUMP, MOTOR], [PUMP, MOTOR], 0)
    cmd.timestamp = time.time()                          # arrived now
    bus.inbox.append(cmd)
    cut = time.monotonic() + 5e-3
    rig._receive(60, cut, until_command=False)
    assert reads and min(reads) >= cut                   # nothing read before the cut
    assert 60 in rig.pending and not bus.inbox
    rig._latch(60)
    assert rig.applied == (PUMP, PUMP, "fresh", 0)
    # a bus without a queue to poll (python-can's virtual) is read as frames come
    rig2, _ = _rig(params, fake_bus)
    assert not rig2.has_queue


def test_a_bus_gone_down_does_not_keep_the_rig_from_its_latch(params, fake_bus):
    """An interface gone down keeps its socket readable and fails every read: the rig
    counts the error and goes on to its latch, it does not read forever."""
    import can

    rig, _ = _rig(params, fake_bus)
    rig._fd = lambda: 3
    rig.queued = lambda: True

    def down(timeout=None):
        raise can.CanOperationError("Network is down")
    rig.bus.recv = down
    rig._receive(70, time.monotonic(), until_command=False)
    assert rig.recv_errors == {"CanOperationError": 1}   # one read, then the latch


def test_the_newest_command_supersedes_an_older_longer_plan(params, fake_bus):
    rig, _ = _rig(params, fake_bus)
    c = rig.codec
    rig._on_frame(_cmd(c, 20, [PUMP] * 6, [PUMP] * 6, 0), 20)
    rig._latch(20)
    rig._on_frame(_cmd(c, 21, [IDLE], [IDLE], 1), 21)   # no plan after it
    rig._latch(21)
    rig._latch(22)   # 20's plan would cover 22, but 21 (idle, no plan) is newer
    assert rig.applied == (IDLE, IDLE, "idled", 0)


def test_a_late_command_is_counted_late_and_its_plan_still_used(params, fake_bus):
    rig, _ = _rig(params, fake_bus)
    c = rig.codec
    rig._latch(30)                  # nothing for 30, and no controller heard from yet:
    assert rig.applied == (IDLE, IDLE, "none", 0)   # nobody missed it
    rig._on_frame(_cmd(c, 30, [PUMP, MOTOR, PUMP], [IDLE, IDLE, MOTOR], 0), 31)  # late
    assert rig.stats.late == 1
    rig._latch(31)
    assert rig.applied == (MOTOR, IDLE, "planned", 1)
    rig._latch(32)
    assert rig.applied == (PUMP, MOTOR, "planned", 2)
    rig._latch(33)                  # past its plan: now a controller is there, and missed
    assert rig.applied == (IDLE, IDLE, "idled", 0)
    assert rig.stats.planned == {1: 1, 2: 1} and rig.stats.idled == 1


def test_a_command_with_a_mode_outside_the_table_is_rejected_whole(params, fake_bus):
    rig, _ = _rig(params, fake_bus)
    c = rig.codec
    rig._on_frame(_cmd(c, 38, [PUMP], [PUMP], 0), 38)    # a controller is there
    good = _cmd(c, 40, [PUMP, PUMP], [PUMP, PUMP], 1)
    start = c.message(P.VALVE_CMD).get_signal_by_name("ModeRod1").start
    word = int.from_bytes(good.data, "little") | (3 << start)    # mode 3: no such mode
    data = bytearray(word.to_bytes(8, "little"))
    data[0] = P.profile2_crc(data, P.data_id(P.VALVE_CMD, 1))     # a valid CRC over it
    bad = good.__class__(arbitration_id=P.VALVE_CMD, data=bytes(data), is_extended_id=False)
    rig._on_frame(bad, 40)
    assert rig.rx.rejected["decode_error"] == 1 and 40 not in rig.pending
    rig._latch(40)
    assert rig.applied == (IDLE, IDLE, "idled", 0)


# -- the controller node's reactions -----------------------------------------------------
@pytest.fixture
def receive_clock(monkeypatch):
    """The node judges a frame's age (its receive timestamp against now) by this clock,
    which stands still: a test that says a frame came 2 ms ago means 2 ms, whatever this
    machine's scheduler did between the frame and its handling (a slow day's stall of a
    few ms made a fresh frame old, and the node caught up on it instead of answering).
    ``receive_clock["now"]``: wall-clock s; frames stamped later are 0 s old."""
    import ddhcd_rt.runtime.node as node_module

    clock = {"now": time.time()}
    monkeypatch.setattr(node_module, "received_age",
                        lambda m: max(0.0, clock["now"] - m.timestamp) if m.timestamp else 0.0)
    return clock


class _Stream:
    """The rig's frames of each sample, with what it applied at the sample before."""

    def __init__(self) -> None:
        self.codec = P.Codec()
        self.alive = P.AliveCounters()

    def frames(self, k, applied=(IDLE, IDLE, "fresh", 0), x=0.1, rx_time=None):
        c, a = self.codec, self.alive
        out = [c.shaft(k, 0.0, 157.0, a.next(P.SHAFT)),
               c.pressure(k, 46.8e5, 30e5, a.next(P.PRESSURE)),
               c.position(k, x, a.next(P.POSITION), applied)]
        for m in out:
            m.timestamp = time.time() if rx_time is None else rx_time
        return out


def _node(params, gains, fake_bus, idled_hold=None, **kw):
    hil = replace(params.hil, plan_horizon=H,
                  idled_hold=params.hil.idled_hold if idled_hold is None else idled_hold)
    node = ControllerNode(make_controller(params, gains, None), fake_bus(), hil=hil,
                          sample_period_s=params.ddm.sample_period_s, **kw)
    node.on_ready()
    return node


def _commands(node):
    return [node.codec.decode(m) for m in node.bus.sent if m.arbitration_id == P.VALVE_CMD]


def test_every_command_carries_the_decision_and_the_plan(params, gains, fake_bus):
    # lock-step (realtime=False): what a command carries, not whether the test process
    # kept a 2 ms pace (a CI run under qemu load saw one frame "old" and 39 commands)
    node, st = _node(params, gains, fake_bus, realtime=False), _Stream()
    for k in range(40):
        for m in st.frames(k):
            node.on_frame(m)
    cmds = _commands(node)
    assert all(d.signals["PlanLength"] == H for d in cmds)   # idle ones too: an idle plan
    assert len(cmds) == 40 and all(int(d.signals["Sample"]) == i + 1
                                   for i, d in enumerate(cmds))
    held = [d for d in cmds if int(d.signals["Sample"]) <= node.sup.first_run_sample]
    assert held and all(d.signals[f"Mode{b}{j}"] == P.MODE_WIRE[IDLE] for d in held
                        for b in ("Piston", "Rod") for j in range(H))
    assert any(d.signals["ModePiston3"] != P.MODE_WIRE[IDLE] for d in cmds)
    assert node.summary().compute_us["p50"] > 0
    # the controller's time of each decided sample, in its parts: they add up to it
    decided = len(cmds) - len(held)
    assert len(node.books.phase_us) == decided and decided > 0
    whole = list(node.books.compute_us)[-decided:]
    assert all(abs(sum(p) - w) < 1.0 and min(p) >= 0 for p, w in zip(node.books.phase_us, whole,
                                                                     strict=True))
    assert set(node.summary().compute_phases_us) == set(PHASES)


def test_the_timing_floor_leaves_the_law_out_and_commands_idle(params, gains, fake_bus,
                                                               receive_clock):
    """``--timing-floor`` (a diagnostic): the same path, states and books, but the law
    never steps and every command, decision and plan, is idle (the load holds); the law's
    and the plan's parts of the time are nil, the rest is measured. Against a normal
    node on the same stream, which does command displacement."""
    floor, normal = (_node(params, gains, fake_bus, realtime=False, timing_floor=on)
                     for on in (True, False))
    st_f, st_n = _Stream(), _Stream()
    for k in range(40):
        for m in st_f.frames(k, x=0.1 + 1e-3 * k):
            floor.on_frame(m)
        for m in st_n.frames(k, x=0.1 + 1e-3 * k):
            normal.on_frame(m)
    modes = [[d.signals[f"Mode{b}{j}"] for b in ("Piston", "Rod") for j in range(H)]
             for d in _commands(floor)]
    assert len(modes) == 40 and floor.state == P.State.RUN
    assert all(m == P.MODE_WIRE[IDLE] for row in modes for m in row)
    assert any(d.signals["ModePiston0"] != P.MODE_WIRE[IDLE] for d in _commands(normal))
    assert floor.ctl.k < floor.sup.first_run_sample   # the law did not step in RUN
    decided = len(floor.books.phase_us)
    assert decided == floor.books.samples_run == 40 - floor.sup.first_run_sample  # RUN from there
    assert all(p[1] == 0.0 and p[2] == 0.0 and p[4] > 0.0 for p in floor.books.phase_us)
    s = floor.summary()
    assert s.timing_floor and not normal.summary().timing_floor
    assert s.rms_position_error_m is None   # nothing tracked, nothing claimed


def test_every_change_of_state_goes_out_at_once_after_its_samples_command(params, gains,
                                                                          fake_bus,
                                                                          receive_clock):
    """CTRL_STATUS is cyclic (100 ms) and spontaneous: each transition has a frame of its
    own with its state and reason, sent at the loop's next turn (after the command of
    the sample that changed it), its E2E counter the next; a HOLD of a few samples is in
    the stream however short, though no heartbeat falls within it."""
    node, st = _node(params, gains, fake_bus, idled_hold=3), _Stream()
    now = [1000.0]

    def sample(k, applied=(IDLE, IDLE, "fresh", 0)):
        for m in st.frames(k, applied=applied):
            node.on_frame(m)
        node._periodic(now[0])   # the loop's turn after the frames (the clock stands)

    for k in range(30):
        sample(k)
    for k in range(30, 33):   # three idled samples: HOLD (rig_idled), then resumed
        sample(k, applied=(IDLE, IDLE, "idled", 0))
    for k in range(33, 45):
        sample(k)
    sent = [(m.arbitration_id, node.codec.decode(m)) for m in node.bus.sent]
    status = [d for fid, d in sent if fid == P.CTRL_STATUS]
    said = [(P.State(int(d.signals["State"])).name, P.Reason(int(d.signals["Reason"])).name)
            for d in status]
    changes = [(t.state.name, t.reason.name) for t in node.sup.transitions]
    # the first frame is the heartbeat (cyclic, once: the clock stands), the rest one a
    # transition, in order; the stream had no other heartbeat
    assert said[1:] == changes and ("HOLD", "rig_idled") in said
    assert [s for s, _ in said[1:]].count("RUN") == 2
    counters = [int(d.signals["E2E_Counter"]) for d in status]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:], strict=False))
    # each goes after the command of the sample that changed it, before the next one
    order = [fid for fid, _ in sent]
    i_hold = [i for i, (fid, d) in enumerate(sent) if fid == P.CTRL_STATUS
              and int(d.signals["State"]) == int(P.State.HOLD)][0]
    assert order[i_hold - 1] == P.VALVE_CMD


def test_idled_samples_are_deadline_misses_and_past_the_threshold_a_hold(params, gains,
                                                                        fake_bus,
                                                                        receive_clock):
    node, st = _node(params, gains, fake_bus, idled_hold=3), _Stream()
    for k in range(30):
        for m in st.frames(k):
            node.on_frame(m)
    assert node.state == P.State.RUN
    for k in range(30, 33):   # the rig reports it had nothing valid for 29, 30, 31
        for m in st.frames(k, applied=(IDLE, IDLE, "idled", 0)):
            node.on_frame(m)
    assert node.sup.deadline_misses == 3 and node.books.applied_sources["idled"] == 3
    assert node.state == P.State.HOLD and node.reason == P.Reason.rig_idled
    # a planned sample is fine: no miss
    node2, st2 = _node(params, gains, fake_bus), _Stream()
    for k in range(40):
        for m in st2.frames(k, applied=(IDLE, IDLE, "planned" if k % 3 else "fresh", 1)):
            node2.on_frame(m)
    assert node2.sup.deadline_misses == 0 and node2.state == P.State.RUN


def test_samples_queued_while_the_loop_was_away_are_caught_up_on_without_commands(
        params, gains, fake_bus, receive_clock):
    """A stall shorter than the plans reach: the frames that waited in the queue are
    stepped on (the estimate follows them) with no command for the samples already
    past; the newest one is commanded; no hold."""
    node, st = _node(params, gains, fake_bus), _Stream()
    ts = params.ddm.sample_period_s
    for k in range(30):
        for m in st.frames(k):
            node.on_frame(m)
    sent = len(_commands(node))
    now = receive_clock["now"]
    for j, k in enumerate(range(30, 34)):    # received 6.5, 4.5, 2.5, 0.5 ms ago
        for m in st.frames(k, applied=(IDLE, IDLE, "planned", j + 1),
                           rx_time=now - (3 - j + 0.25) * ts):
            node.on_frame(m)
    cmds = _commands(node)[sent:]
    assert [int(d.signals["Sample"]) for d in cmds] == [34]
    assert node.books.caught_up == 3 and node.state == P.State.RUN and node.sup.holds == 0
    assert node.ctl.k == 33


def test_frames_older_than_the_plans_reach_hold_the_controller(params, gains, fake_bus,
                                                               receive_clock):
    node, st = _node(params, gains, fake_bus), _Stream()
    ts = params.ddm.sample_period_s
    for k in range(30):
        for m in st.frames(k):
            node.on_frame(m)
    for m in st.frames(30, rx_time=receive_clock["now"] - (H + 1) * ts):
        node.on_frame(m)
    assert node.state == P.State.HOLD and node.reason == P.Reason.late_sample
    assert node.rx.rejected["stale"] >= 1


def test_a_stall_past_the_plans_reach_is_tracked_and_resumed_from(params, gains, fake_bus,
                                                                 receive_clock):
    """The loop was away longer than the plans reach: the samples it finds queued that
    are older than the reach are stale (rejected for deciding, a hold: nothing decided
    on them), but the law tracks each (the estimate on its measurement, the rig's idle,
    the integral states kept), and the younger ones after them; a fresh sample resumes
    from that state, not from a reset."""
    node, st = _node(params, gains, fake_bus), _Stream()
    ts = params.ddm.sample_period_s
    for k in range(30):
        for m in st.frames(k):
            node.on_frame(m)
    run = node.books.samples_run
    xi = node.ctl.w[node.ctl._ixi:node.ctl._ixi + 2].copy()
    now = receive_clock["now"]
    for j, k in enumerate(range(30, 44)):   # queued: received 27, 25, ... 1 ms ago
        for m in st.frames(k, applied=(IDLE, IDLE, "idled", 0),
                           rx_time=now - (13.5 - j) * ts):
            node.on_frame(m)
    # 30 ... 37 are older than the plans reach: more of them than the plans cover
    assert node.asm.stale_s == pytest.approx(H * ts)
    assert node.rx.rejected["stale"] == 8 * 3
    assert node.sup.holds == 1 and node.state == P.State.HOLD
    assert node.books.samples_run == run                # nothing decided on them
    assert node.books.tracked == 14 and node.ctl.k == 43
    np.testing.assert_array_equal(node.ctl.w[node.ctl._ixi:node.ctl._ixi + 2], xi)
    for k in range(44, 46):   # 43 (1 ms old) was the first good sample; 45 the third
        for m in st.frames(k, applied=(IDLE, IDLE, "fresh", 0)):
            node.on_frame(m)
    assert node.state == P.State.RUN and node.books.resumes_warm == 1


def test_the_bus_opens_after_the_warm_up(params, gains, fake_bus):
    order = []
    node = ControllerNode(make_controller(params, gains, None),
                          lambda: (order.append("open"), fake_bus())[1],
                          hil=params.hil, sample_period_s=params.ddm.sample_period_s,
                          duration_s=0.0)
    real = node.warm_up
    node.warm_up = lambda: (order.append("warm"), real())[1]
    node.run()
    assert order == ["warm", "open"] and node.bus is not None
