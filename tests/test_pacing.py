"""The worker's pacing: a publication budget over all robots, and summary rounds spread in time."""
from __future__ import annotations

from dataclasses import dataclass

import pytest

from ffcomp.service.config import parse_fleet
from ffcomp.service.errors import ConfigError
from ffcomp.service.pacing import SPREAD, PublicationBudget, SummaryRounds


@dataclass(eq=False)
class _Slot:
    name: str
    last_publish: float = 0.0
    dirty: bool = True


def _publish(budget: PublicationBudget, touched: list[_Slot], now: float) -> list[str]:
    for s in touched:  # they learned in this batch
        s.dirty = True
    out = budget.due(touched, now)
    for s in out:
        s.last_publish, s.dirty = now, False
    return [s.name for s in out]


def test_no_budget_publishes_every_robot_whose_interval_passed() -> None:
    b: PublicationBudget[_Slot] = PublicationBudget(0.0, 0.05)
    slots = [_Slot("a", 0.0), _Slot("b", 0.98), _Slot("c", 0.5)]
    assert sorted(_publish(b, slots, 1.0)) == ["a", "c"] and b.deferred == 0
    # b waits for its interval without learning again, and is published once it has passed
    assert b.waiting == 1 and b.next_due(1.0) == pytest.approx(1.03)
    assert [s.name for s in b.due((), 1.03)] == ["b"]


def test_budget_caps_publications_and_serves_the_longest_unpublished_first() -> None:
    b: PublicationBudget[_Slot] = PublicationBudget(100.0, 0.05)  # 5 tokens at most at once
    slots = [_Slot(f"r{i}", last_publish=-1.0 - i * 0.01) for i in range(20)]  # r19 waited longest
    first = _publish(b, slots, 0.0)
    assert first == ["r19", "r18", "r17", "r16", "r15"] and b.deferred == 15 and b.waiting == 15
    assert _publish(b, slots, 0.0) == []  # no token left at the same instant
    assert b.next_due(0.0) == pytest.approx(0.01)  # the next token
    assert _publish(b, slots, 0.03) == ["r14", "r13", "r12"]  # 0.03 s x 100/s
    # over a second of a busy worker every robot gets its turn, and no more than the budget
    published: list[str] = []
    for k in range(1, 101):
        published += _publish(b, slots, 0.03 + 0.01 * k)
    assert len(published) <= 100 + 1
    counts = {name: published.count(name) for name in {s.name for s in slots}}
    assert max(counts.values()) - min(counts.values()) <= 1  # fair: everyone about equally often


def test_robots_held_back_are_published_later_without_learning_again() -> None:
    b: PublicationBudget[_Slot] = PublicationBudget(10.0, 0.05)  # one token at a time
    slots = [_Slot(f"r{i}", last_publish=-1.0) for i in range(3)]
    first = _publish(b, slots, 0.0)
    assert len(first) == 1 and b.waiting == 2
    got = []
    for t in (0.05, 0.1, 0.15, 0.2):  # the idle worker's calls: nobody learned meanwhile
        for s in b.due((), t):
            s.last_publish, s.dirty = t, False
            got.append(s.name)
    assert sorted(got + first) == ["r0", "r1", "r2"] and b.waiting == 0
    slots[0].dirty = True  # one learned again, then was published by a control op
    b.due([slots[0]], 1.0)
    slots[0].dirty = False
    assert b.due((), 2.0) == [] and b.waiting == 0 and b.next_due(2.0) is None


def test_a_long_batch_earns_the_budget_of_its_length() -> None:
    # publish_interval 0 (a bucket of one token): 10 robots per 5 ms batch, against 1000/s
    b: PublicationBudget[_Slot] = PublicationBudget(1000.0, 0.0)
    slots = [_Slot(f"r{i}") for i in range(10)]
    n = sum(len(_publish(b, slots, 0.005 * k)) for k in range(1, 201))
    assert 900 <= n <= 1001  # one second: the budget, not one publication per batch
    # a 100 ms batch with 100 robots due: 100 tokens, not the 5 of one interval
    b2: PublicationBudget[_Slot] = PublicationBudget(1000.0, 0.005)
    many = [_Slot(f"m{i}", last_publish=-1.0) for i in range(300)]
    _publish(b2, many, 0.0)
    assert len(_publish(b2, many, 0.1)) == 100


def test_budget_that_does_not_bind_changes_nothing() -> None:
    b: PublicationBudget[_Slot] = PublicationBudget(1000.0, 0.05)
    slots = [_Slot(f"r{i}") for i in range(11)]
    for k in range(1, 200):  # 11 robots, a batch every 5 ms: each published every 50 ms
        _publish(b, slots, 0.005 * k)
    assert b.deferred == 0


def test_budget_is_a_server_setting_checked_by_the_fleet_file() -> None:
    server = parse_fleet('[server]\npublish_budget = 250\nsummary_budget = 20\n[classes.x]\nlearner = "rls"\n'
                         '[robots]\ndefault = "x"\n').server
    assert server.publish_budget == 250.0 and server.summary_budget == 20.0
    with pytest.raises(ConfigError, match="publish_budget"):
        parse_fleet('[server]\npublish_budget = -1\n[classes.x]\nlearner = "rls"\n[robots]\ndefault = "x"\n')
    with pytest.raises(ValueError, match="publish_budget"):
        PublicationBudget(float("nan"), 0.05)


def test_summary_rounds_spread_every_robot_over_the_interval() -> None:
    members = [f"r{i}" for i in range(100)]
    rounds = SummaryRounds(1.0, lambda: list(members), start=0.0)
    assert rounds.due(0.5) == [] and rounds.next_due() == 1.0  # the first round after one interval
    got: list[tuple[float, str]] = []
    t = 1.0
    while t < 2.0:
        got += [(t, r) for r in rounds.due(t)]
        t = round(t + 0.01, 10)
    assert [r for _, r in got] == members  # each once, in order
    times = [t for t, _ in got]
    assert max(times) <= 1.0 + SPREAD + 1e-9
    per_step = [times.count(x) for x in sorted(set(times))]
    assert max(per_step) <= 3  # 100 robots over 50 steps: two or three at a time, never all


def test_a_round_left_unfinished_is_finished_when_the_next_begins() -> None:
    members = ["a", "b", "c", "d"]
    rounds = SummaryRounds(1.0, lambda: list(members), start=0.0)
    assert rounds.due(1.0) == []  # the round begins
    assert rounds.due(1.2) == ["a", "b"]  # 0.2 of the 0.5 s spread: 2 of 4
    members.append("e")
    assert rounds.due(2.0) == ["c", "d"]  # the rest of the old round; the new one starts empty-handed
    assert rounds.next_due() == pytest.approx(2.0 + SPREAD / 5)
    assert rounds.due(2.0 + SPREAD) == ["a", "b", "c", "d", "e"]
    assert rounds.next_due() == 3.0


def test_a_fleet_larger_than_the_summary_budget_gets_longer_rounds() -> None:
    members = [f"r{i}" for i in range(1000)]
    rounds = SummaryRounds(1.0, lambda: list(members), start=0.0, per_second=200.0)
    got: list[float] = []
    t = 1.0
    while t <= 6.0:
        got += [t] * len(rounds.due(t))
        t = round(t + 0.01, 10)
    assert len(got) == 1000  # one 5 s round (1000 / 200 per s); the next begins at 6 s
    for second in range(1, 6):  # at the budget's rate, never above it
        assert abs(sum(second <= x < second + 1 for x in got) - 200) <= 2
    small = SummaryRounds(1.0, lambda: ["a", "b"], start=0.0, per_second=200.0)
    small.due(1.0)
    assert small.next_due() == pytest.approx(1.0 + SPREAD / 2)  # a small fleet keeps the interval
    with pytest.raises(ValueError, match="summary_budget"):
        SummaryRounds(1.0, list, start=0.0, per_second=-1.0)
