"""The sample-sequence policy on its own: seqs in, verdicts and counts out (no zenoh, no clock)."""
import pytest

from ffva_service.sample_sequence import MAX_GAP_TICKS, RESYNC_TICKS, Arrival, SampleSequence


def verdicts(sequence: SampleSequence, seqs) -> list[str]:
    return [sequence.arrive(seq).value for seq in seqs]


def test_successors_are_stepped_one_tick_each():
    s = SampleSequence()
    assert verdicts(s, [7, 8, 9]) == ["next"] * 3
    assert s.last_seq == 9 and s.ticks == 1 and not s.gap_active
    assert s.counts == {"stale": 0, "ahead": 0, "gaps": 0, "restarts": 0, "jumps": 0, "missing": 0}


def test_a_gap_up_to_the_limit_is_stepped_over_the_elapsed_ticks_and_raises_the_fault_once():
    s = SampleSequence()
    s.arrive(100)
    assert s.arrive(104) is Arrival.GAP and s.ticks == 4 and s.gap_raised and s.gap_active
    assert s.arrive(105) is Arrival.NEXT and s.ticks == 1 and not s.gap_raised
    assert s.arrive(105 + MAX_GAP_TICKS) is Arrival.GAP and s.ticks == MAX_GAP_TICKS
    assert not s.gap_raised  # held already
    assert s.counts["gaps"] == 2 and s.counts["missing"] == 3 + MAX_GAP_TICKS - 1


def test_stale_and_far_ahead_samples_are_dropped_and_do_not_move_the_last_seq():
    s = SampleSequence()
    verdicts(s, [10, 11])
    assert verdicts(s, [11, 5, 11 + MAX_GAP_TICKS + 1, 10**9]) == ["stale", "stale", "ahead", "ahead"]
    assert s.last_seq == 11 and not s.gap_active
    assert s.arrive(12) is Arrival.NEXT
    assert s.counts["stale"] == 2 and s.counts["ahead"] == 2


@pytest.mark.parametrize("start, kind, counted", [(0, "restart", "restarts"), (5000, "jump", "jumps")])
def test_a_run_of_successors_elsewhere_is_a_new_source(start, kind, counted):
    s = SampleSequence()
    verdicts(s, [1000, 1001])
    dropped = "stale" if kind == "restart" else "ahead"
    assert verdicts(s, range(start, start + RESYNC_TICKS)) == [dropped] * (RESYNC_TICKS - 1) + [kind]
    assert s.last_seq == start + RESYNC_TICKS - 1 and s.ticks == 1 and s.gap_raised
    assert s.counts[counted] == 1 and s.counts[dropped] == RESYNC_TICKS - 1
    assert s.arrive(start + RESYNC_TICKS) is Arrival.NEXT


def test_a_sample_stepped_in_between_ends_the_run():
    s = SampleSequence()
    verdicts(s, [1000])
    assert verdicts(s, [3, 4, 1001, 5, 6, 7]) == ["stale", "stale", "next", "stale", "stale", "restart"]
    assert verdicts(s, [3, 2, 3]) == ["stale", "stale", "stale"]  # not successors: no run


def test_the_sample_gap_fault_is_held_for_a_whole_cycle_after_the_last_gap():
    s = SampleSequence()
    s.arrive(0)
    assert not s.after_step(1)  # no gap: nothing to end
    s.arrive(3)
    assert [s.after_step(c) for c in (1, 1, 2)] == [False, False, False]  # resumes in cycle 1, cycle 2 is whole...
    s.arrive(5)  # ...but another gap starts the hold again
    assert [s.after_step(c) for c in (2, 3, 3)] == [False, False, False]
    assert s.after_step(4) and not s.gap_active
    assert not s.after_step(5)


def test_identify_follows_every_newer_seq_and_never_resyncs():
    s = SampleSequence(max_gap_ticks=None, resync_ticks=None)
    assert verdicts(s, [0, 1, 10**6, 3, 4, 5, 6]) == ["next", "next", "gap", "stale", "stale", "stale", "stale"]
    assert s.ticks == 10**6 - 1 and s.counts["missing"] == 10**6 - 2 and s.counts["stale"] == 4


@pytest.mark.parametrize("args, error", [({"max_gap_ticks": 0}, "max_gap_ticks must be a positive integer or None"),
                                         ({"resync_ticks": 1.5}, "resync_ticks must be a positive integer or None")])
def test_bad_limits_are_refused(args, error):
    with pytest.raises(ValueError, match=f"^{error}, got"):
        SampleSequence(**args)
