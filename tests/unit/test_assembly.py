"""Sample assembly as a pure class: frames in, a complete sample or a rejection out."""

from __future__ import annotations

from ddhcd_rt.runtime import assembly as A
from ddhcd_rt.wire import protocol as P

CODEC = P.Codec()


def frames(k: int, counter: int = 0) -> list[P.Decoded]:
    return [CODEC.decode(m) for m in (CODEC.shaft(k, 0.0, 157.0, counter),
                                      CODEC.pressure(k, 47e5, 40e5, counter),
                                      CODEC.position(k, 0.1, counter))]


def feed(asm: A.SampleAssembler, ds, age: float = 0.0) -> list:
    out = []
    for d in ds:
        out += asm.frame(d, age)
    return out


def test_three_frames_make_a_sample_in_any_order():
    asm = A.SampleAssembler(stale_s=0.004)
    f = frames(0)
    out = feed(asm, [f[2], f[0], f[1]])
    assert len(out) == 1 and isinstance(out[0], A.Complete)
    assert out[0].k == 0 and out[0].consecutive and set(out[0].frames) == set(P.SAMPLE_FRAMES)
    assert asm.k_last == 0
    out = feed(asm, frames(2))
    assert out[-1].k == 2 and not out[-1].consecutive  # one was skipped: out of order


def test_numbers_unwrap_past_the_8_and_16_bit_fields():
    asm = A.SampleAssembler(stale_s=1.0)
    for k in range(0, 70_000, 97):  # SampleLow wraps every 256, Sample every 65536
        asm.k_last = k - 1
        out = feed(asm, frames(k))
        assert isinstance(out[-1], A.Complete) and out[-1].k == k


def test_a_node_that_joins_a_running_stream_follows_it_from_its_first_shaft():
    """A controller (re)started while the rig is at sample 750: the 8-bit tags of the
    first frames cannot say where the stream is; the first SHAFT does, and the next
    sample completes (it used to unwrap PRESSURE and POSITION against sample 0 forever)."""
    asm = A.SampleAssembler(stale_s=1.0)
    f750, f751, f752 = frames(750), frames(751), frames(752)
    out = feed(asm, f750[1:]) + feed(asm, f751) + feed(asm, f752)
    done = [e.k for e in out if isinstance(e, A.Complete)]
    assert done == [751, 752] and asm.k_last == 752


def test_a_node_that_joins_in_the_upper_half_of_the_16_bit_count_follows_it():
    """A controller started while the rig's 16-bit sample count is above 32 768 (a rig
    that has run over 65 s, half of the time): the first SHAFT's sample is taken as it
    is, not unwrapped to below zero (every frame was then "already past" until the count
    wrapped, up to 65 s later: a controller that never left READY)."""
    for k in (32_769, 40_000, 65_535, 65_536 + 40_000):
        asm = A.SampleAssembler(stale_s=1.0)
        out = feed(asm, frames(k)) + feed(asm, frames(k + 1))
        done = [e.k for e in out if isinstance(e, A.Complete)]
        assert done == [k % 65_536, k % 65_536 + 1], k   # and on, unwrapped
        assert not [e for e in out if isinstance(e, A.Reject)], k


def test_a_second_frame_of_a_kind_and_an_old_sample_are_rejected():
    asm = A.SampleAssembler(stale_s=1.0)
    f = frames(5)
    asm.k_last = 4
    assert feed(asm, [f[0]]) == []
    out = feed(asm, [f[0]])
    assert out == [A.Reject("wrong_sample", "second SHAFT for sample 5")]
    feed(asm, f[1:])
    out = feed(asm, frames(5)[:1])  # sample 5 was decided: stale
    assert len(out) == 1 and out[0].kind == "stale"


def test_a_newer_sample_gives_up_the_incomplete_one_and_holds():
    asm = A.SampleAssembler(stale_s=1.0)
    asm.k_last = 9
    feed(asm, frames(10)[:2])
    assert feed(asm, frames(11)[:1]) == []   # 10 may still complete (next test)
    out = feed(asm, frames(12)[:1])
    assert A.Reject("wrong_sample", "sample 10 incomplete when 12 began") in out
    assert A.Hold("incomplete_sample") in out and 10 not in asm.parts
    out = feed(asm, frames(11)[1:])          # 11 complete: 12 may still come
    assert isinstance(out[-1], A.Complete) and out[-1].k == 11 and 12 in asm.parts
    asm2 = A.SampleAssembler(stale_s=1.0)
    asm2.k_last = 9
    feed(asm2, frames(10)[:2])
    out = feed(asm2, frames(11))             # 11 complete before 10: 10 never will be
    assert A.Reject("wrong_sample", "sample 10 incomplete when 11 was complete") in out
    assert isinstance(out[-1], A.Complete) and out[-1].k == 11 and asm2.parts == {}


def test_the_last_frame_of_a_sample_may_come_after_the_first_of_the_next():
    """On a CAN bus that is behind, SHAFT and PRESSURE of sample k + 1 (ids 0x100, 0x101)
    win the arbitration over POSITION of k (0x102): both samples still complete."""
    asm = A.SampleAssembler(stale_s=1.0)
    asm.k_last = 9
    f10, f11 = frames(10), frames(11)
    out = feed(asm, [f10[0], f10[1], f11[0], f11[1], f10[2], f11[2]])
    assert [e.k for e in out if isinstance(e, A.Complete)] == [10, 11]
    assert not [e for e in out if isinstance(e, (A.Reject, A.Hold))]


def test_frames_older_than_the_plans_reach_are_never_decided_on_younger_ones_say_their_age():
    """Older than the plans reach: rejected (stale) with a hold, and the sample, complete,
    says it is stale (the law tracks it, never decides on it); older than ``drop_s``:
    dropped, no sample; younger: a sample with its age (caught up on)."""
    asm = A.SampleAssembler(stale_s=0.012, drop_s=0.5)
    out = feed(asm, frames(0), age=0.013)
    assert A.Hold("late_sample") in out
    assert [e.kind for e in out if isinstance(e, A.Reject)] == ["stale"] * 3
    done = [e for e in out if isinstance(e, A.Complete)]
    assert len(done) == 1 and done[0].k == 0 and done[0].stale
    out = feed(asm, frames(1), age=0.6)   # older than drop_s: nothing of it is kept
    assert not [e for e in out if isinstance(e, A.Complete)] and asm.k_last == 1
    assert A.Hold("late_sample") in out
    out = feed(asm, frames(2), age=0.005)  # queued while the loop was away: caught up on
    assert isinstance(out[-1], A.Complete) and out[-1].age_s == 0.005
    assert not out[-1].stale and out[-1].consecutive


def test_an_e2e_failure_gives_up_the_sample_in_progress_or_the_next_one():
    asm = A.SampleAssembler(stale_s=1.0)
    asm.k_last = 2
    feed(asm, frames(3)[:1])
    assert asm.e2e_failure() == [A.Hold("e2e_error"), A.GiveUp(3)]
    # between samples: the next one seen is given up (poisoned)
    assert asm.e2e_failure() == [A.Hold("e2e_error")] and asm.poison
    out = feed(asm, frames(4))
    assert out[0] == A.GiveUp(4) and not any(isinstance(e, A.Complete) for e in out)


def test_after_a_silence_a_stream_that_begins_again_is_followed():
    asm = A.SampleAssembler(stale_s=1.0)
    asm.k_last = 1000
    assert feed(asm, frames(0)[:1])[0].kind == "stale"  # numbers went back: not without
    asm.silence()
    out = feed(asm, frames(0))
    assert out[0] == A.Resync(1000, 0) and isinstance(out[-1], A.Complete)
    assert out[-1].k == 0 and asm.resyncs == 1 and not asm.silent


def test_frames_that_are_not_part_of_a_sample_are_ignored():
    asm = A.SampleAssembler(stale_s=1.0)
    d = CODEC.decode(CODEC.accumulator(0, 40e5, 25e5, 0))
    assert asm.frame(d) == [] and asm.parts == {}
