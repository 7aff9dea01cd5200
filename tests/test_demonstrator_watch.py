"""How long a run has had no demonstrator, and what its progress line says then."""

from __future__ import annotations

from services.learner.demonstrators import NO_DEMONSTRATOR_AFTER, DemonstratorWatch, absence_note


def test_the_gap_runs_from_the_last_demonstrator_leaving_to_the_next_arriving():
    watch = DemonstratorWatch(now=0.0)
    assert watch.absent_for(now=2.0) == 2.0  # none yet at the start
    watch.changed("rrt-0", alive=True, now=3.0)
    watch.changed("human-0", alive=True, now=4.0)
    watch.changed("rrt-0", alive=False, now=10.0)
    assert watch.absent_for(now=50.0) == 0.0  # the station is still there
    watch.changed("human-0", alive=False, now=60.0)
    assert watch.absent_for(now=100.0) == 40.0
    watch.changed("rrt-0", alive=True, now=110.0)
    assert watch.absent_for(now=120.0) == 0.0
    assert watch.absent_total(now=120.0) == 3.0 + 50.0
    watch.changed("rrt-0", alive=True, now=121.0)  # a token seen twice changes nothing
    watch.changed("rrt-9", alive=False, now=122.0)  # nor does one never seen going
    assert watch.alive == {"rrt-0"} and watch.absent_total(now=130.0) == 53.0


def test_the_note_waits_for_the_grace_and_for_demos_still_owed():
    assert absence_note(NO_DEMONSTRATOR_AFTER - 1, 2, 5) == ""
    assert absence_note(NO_DEMONSTRATOR_AFTER, 5, 5) == ""  # the budget is spent: no matter
    note = absence_note(41.0, 2, 5)
    assert note == "no demonstrator alive for 41 s: 3 of 5 demos cannot come"
