"""The EARLY query rule on hand-computed sequences (Algorithm 1 of the paper)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from early.query import CurrentQuery, EarlyQuery, query_id


def feature(i: float) -> np.ndarray:
    return np.array([i, 4.0, 10.0, 16.0], dtype=np.float32)


def feed(rule: EarlyQuery, uncertainties: list[float]) -> list[np.ndarray | None]:
    return [rule.observe(feature(u), u) for u in uncertainties]


@pytest.mark.parametrize(
    ("history", "ratio", "index"), [(20, 0.35, 7), (20, 0.40, 8), (20, 0.55, 11)]
)
def test_threshold_index_is_rounded_history_times_ratio(history: int, ratio: float, index: int):
    assert EarlyQuery(history, ratio, 60).threshold_index == index


def test_no_query_until_history_holds_n_plus_one():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10)
    assert feed(rule, [1, 2, 3, 4]) == [None] * 4
    assert rule.threshold is None
    query = rule.observe(feature(5), 5.0)
    # H_u = [1, 2, 3, 4, 5], sorted desc [5, 4, 3, 2, 1], index round(4 * 0.5) = 2 -> 3.
    assert rule.threshold == 3.0
    np.testing.assert_array_equal(query, feature(5))
    assert rule.used == 1 and rule.remaining == 9


def test_threshold_comparison_is_strict():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10)
    feed(rule, [1, 2, 3, 4, 5])  # history is now [2, 3, 4, 5]
    # H_u = [2, 3, 4, 5, 3.5] -> sorted [5, 4, 3.5, 3, 2], threshold 3.5; 3.5 > 3.5 is false.
    assert rule.observe(feature(3.5), 3.5) is None
    assert rule.threshold == 3.5


def test_query_is_argmax_of_history_not_current():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10)
    feed(rule, [1, 2, 3, 4, 5, 3.5])  # history is now [3, 4, 5, 3.5]
    # H_u = [3, 4, 5, 3.5, 4.5] -> threshold 4; 4.5 > 4, but the most uncertain is 5.
    query = rule.observe(feature(4.5), 4.5)
    np.testing.assert_array_equal(query, feature(5))


def test_budget_stops_queries():
    rule = EarlyQuery(history=2, ratio=0.5, budget=2)
    # index 1 of three: a rising sequence beats the threshold at every full decision.
    results = feed(rule, [1, 2, 3, 4, 5, 6])
    asked = [r for r in results if r is not None]
    assert len(asked) == 2 and rule.used == 2 and rule.remaining == 0
    assert rule.observe(feature(100), 100.0) is None


def test_oldest_entry_is_dropped_after_each_full_decision():
    rule = EarlyQuery(history=3, ratio=0.34, budget=0)
    feed(rule, [9, 1, 1, 1])  # 9 is dropped after the fourth roll-out
    assert len(rule.uncertainties) == 3
    assert list(rule.uncertainties) == [1, 1, 1]
    # Had 9 stayed, it would remain the argmax; with a budget the next query proves it is gone.
    rule.budget = 5
    query = rule.observe(feature(2), 2.0)
    np.testing.assert_array_equal(query, feature(2))


def test_decision_reports_the_queried_uncertainty():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10)
    feed(rule, [1, 2, 3, 4, 5, 3.5])
    decision = rule.decide(feature(4.5), 4.5)
    assert decision.feature_uncertainty == 5.0 and decision.threshold == 4.0


def test_stored_feature_is_a_copy():
    rule = EarlyQuery(history=2, ratio=1.0, budget=5)
    f = feature(5)
    rule.observe(f, 5.0)
    f[0] = 99.0
    rule.observe(feature(1), 1.0)
    query = rule.observe(feature(2), 2.0)  # threshold is the minimum, 1; argmax is the first
    np.testing.assert_array_equal(query, feature(5))


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="ratio"):
        EarlyQuery(20, 1.5, 60)
    with pytest.raises(ValueError, match="history"):
        EarlyQuery(0, 0.3, 60)
    with pytest.raises(ValueError, match="finite"):
        EarlyQuery(20, 0.3, 60).observe(feature(1), float("nan"))


def test_ratio_zero_never_queries_because_nothing_beats_the_maximum():
    rule = EarlyQuery(history=2, ratio=0.0, budget=5)
    assert feed(rule, [1, 2, 3, 4, 5]) == [None] * 5


def test_distinct_variant_removes_the_queried_entry_instead_of_the_oldest():
    paper = EarlyQuery(history=4, ratio=0.5, budget=10)
    distinct = EarlyQuery(history=4, ratio=0.5, budget=10, distinct=True)
    for rule in (paper, distinct):
        feed(rule, [1, 2, 3, 4, 5])  # both query feature 5
    assert list(paper.uncertainties) == [2, 3, 4, 5]
    assert list(distinct.uncertainties) == [1, 2, 3, 4]
    np.testing.assert_array_equal(paper.observe(feature(4.5), 4.5), feature(5))
    np.testing.assert_array_equal(distinct.observe(feature(4.5), 4.5), feature(4.5))


def test_failed_only_asks_for_the_most_uncertain_start_that_missed_the_goal():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10, failed_only=True)
    for u, solved in [(1, False), (2, False), (9, True), (3, False)]:
        assert rule.observe(feature(u), u, solved=solved) is None
    # H_u = [1, 2, 9, 3, 5] -> threshold 3 (the solved 9 still counts); 5 > 3 asks, and
    # the most uncertain start is 9, solved, so the query goes to 5, the next that failed.
    decision = rule.decide(feature(5), 5.0, solved=False)
    assert rule.threshold == 3.0 and decision.query_id == "q0001"
    np.testing.assert_array_equal(decision.feature, feature(5))
    assert decision.feature_uncertainty == 5.0
    paper = EarlyQuery(history=4, ratio=0.5, budget=10)
    for u, solved in [(1, False), (2, False), (9, True), (3, False)]:
        paper.observe(feature(u), u, solved=solved)
    np.testing.assert_array_equal(paper.observe(feature(5), 5.0), feature(9))


def test_failed_only_keeps_the_budget_when_every_start_in_the_history_was_solved():
    rule = EarlyQuery(history=2, ratio=0.5, budget=3, failed_only=True)
    decisions = [rule.decide(feature(u), u, solved=True) for u in (1, 2, 3, 4)]
    assert [d.feature for d in decisions] == [None] * 4
    assert rule.used == 0 and rule.threshold == 3.0
    decision = rule.decide(feature(8), 8.0, solved=False)
    np.testing.assert_array_equal(decision.feature, feature(8))
    assert decision.query_id == "q0001" and rule.remaining == 2


def test_failed_only_with_the_roll_outs_own_start_asks_only_after_a_failure():
    rule = CurrentQuery(history=2, ratio=0.5, budget=5, failed_only=True)
    feed(rule, [1, 2])
    assert rule.observe(feature(3), 3.0, solved=True) is None and rule.used == 0
    np.testing.assert_array_equal(rule.observe(feature(4), 4.0), feature(4))


def test_a_snapshot_without_outcomes_restores_as_failed_roll_outs():
    rule = EarlyQuery(history=3, ratio=0.5, budget=5, failed_only=True)
    old = {"used": 1, "threshold": 2.0, "features": [[1, 4, 10, 16]], "uncertainties": [1.0]}
    rule.restore(old)
    assert list(rule.solved) == [False]


@pytest.mark.parametrize(
    ("ratio", "index"), [(0.35, 6), (0.30, 5), (0.40, 7), (0.55, 10), (0.0, 0)]
)
def test_reference_threshold_index_is_int_history_times_ratio_minus_one(ratio: float, index: int):
    assert EarlyQuery(20, ratio, 60, threshold_rule="reference").threshold_index == index


def test_reference_rule_ranks_the_roll_out_against_the_history_before_it():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10, threshold_rule="reference")
    assert feed(rule, [1, 2, 3, 4]) == [None] * 4
    # Before it: [1, 2, 3, 4], sorted desc [4, 3, 2, 1], index int(4 * 0.5) - 1 = 1 -> 3.
    # 3 >= 3 asks, for the most uncertain of all five entries: 4.
    np.testing.assert_array_equal(rule.observe(feature(3), 3.0), feature(4))
    assert rule.threshold == 3.0 and rule.used == 1
    # History now [2, 3, 4, 3]: threshold 3 again; 2.9 < 3 does not ask.
    assert rule.observe(feature(2.9), 2.9) is None
    assert list(rule.uncertainties) == [3.0, 4.0, 3.0, 2.9]


def test_the_two_rules_differ_on_a_tie_with_the_threshold():
    history = [1.0, 2.0, 3.0, 4.0]
    ours = EarlyQuery(history=4, ratio=0.5, budget=10)
    reference = EarlyQuery(history=4, ratio=0.5, budget=10, threshold_rule="reference")
    feed(ours, history)
    feed(reference, history)
    # Ours: [1, 2, 3, 4, 3] sorted [4, 3, 3, 2, 1], index 2 -> 3; 3 > 3 is false.
    assert ours.observe(feature(3), 3.0) is None
    assert reference.observe(feature(3), 3.0) is not None


def test_a_rule_told_it_may_not_ask_records_the_roll_out_only():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10, threshold_rule="reference")
    feed(rule, [1, 2, 3, 4])
    decision = rule.decide(feature(9), 9.0, may_ask=False)
    assert decision.feature is None and decision.threshold == 3.0 and rule.used == 0
    assert list(rule.uncertainties) == [2.0, 3.0, 4.0, 9.0]


def test_an_unknown_threshold_rule_is_refused():
    with pytest.raises(ValueError, match="unknown threshold rule 'median'"):
        EarlyQuery(threshold_rule="median")


def test_query_ids_count_the_queries_from_one():
    rule = EarlyQuery(history=4, ratio=0.5, budget=10)
    feed(rule, [1, 2, 3, 4])
    decisions = [rule.decide(feature(u), u) for u in (5.0, 6.0, 0.5)]
    assert [d.query_id for d in decisions] == ["q0001", "q0002", None]
    assert query_id("u", 0) == "u0000" and query_id("t", 12) == "t0012"


@pytest.mark.parametrize(
    "make",
    [
        lambda: EarlyQuery(history=5, ratio=0.4, budget=6),
        lambda: EarlyQuery(history=5, ratio=0.4, budget=6, distinct=True),
        lambda: EarlyQuery(history=5, ratio=0.4, budget=6, threshold_rule="reference"),
        lambda: CurrentQuery(history=5, ratio=0.4, budget=6),
        lambda: EarlyQuery(history=5, ratio=0.4, budget=6, distinct=True, failed_only=True),
    ],
)
@pytest.mark.parametrize("seen", [0, 3, 12])
def test_a_restored_rule_decides_as_the_one_it_was_saved_from(make, seen: int):
    rng = np.random.default_rng(seen)
    before, after = rng.uniform(0, 10, size=seen), rng.uniform(0, 10, size=30)
    solved = rng.random(size=seen + 30) < 0.5
    rule = make()
    for u, hit in zip(before, solved, strict=False):
        rule.observe(feature(u), u, solved=bool(hit))
    saved = json.loads(json.dumps(rule.state()))  # survives the broker's JSON snapshot
    again = make()
    again.restore(saved)
    assert again.state() == rule.state()
    for u, hit in zip(after, solved[seen:], strict=True):
        mine = rule.decide(feature(u), u, solved=bool(hit))
        theirs = again.decide(feature(u), u, solved=bool(hit))
        assert (mine.query_id, mine.threshold, mine.feature_uncertainty) == (
            theirs.query_id,
            theirs.threshold,
            theirs.feature_uncertainty,
        )
        np.testing.assert_array_equal(mine.feature, theirs.feature)
    assert again.state() == rule.state() and again.remaining == rule.remaining


def test_a_state_too_long_for_the_rule_is_refused():
    rule = EarlyQuery(history=8, ratio=0.5, budget=10)
    feed(rule, list(range(8)))
    with pytest.raises(ValueError, match="history of 8 features"):
        EarlyQuery(history=4, ratio=0.5, budget=10).restore(rule.state())
