"""The event table: complete, consistent, and the only place effects and priorities are declared."""

from __future__ import annotations

from service.decision.events import EDGE_EVENTS, EFFECT_ORDER, EVENTS, Effect, Event, by_priority


def test_events_defined() -> None:
    """Every Event has an entry in the table, and the table names nothing else."""
    assert set(EVENTS) == set(Event)


def test_priorities_are_unique() -> None:
    """No two events tie, so the deciding event of a step is always unique."""
    priorities = [spec.priority for spec in EVENTS.values()]
    assert len(priorities) == len(set(priorities))


def test_priorities_follow_effect_severity() -> None:
    """A more severe effect always outranks a milder one."""
    ranked = [EFFECT_ORDER.index(EVENTS[e].effect) for e in by_priority(EVENTS)]
    assert ranked == sorted(ranked)


def test_every_effect_is_used() -> None:
    """Each effect the machine implements is the effect of at least one event."""
    assert {spec.effect for spec in EVENTS.values()} == set(Effect)


def test_edge_events_follow_a_loss() -> None:
    """Every *_BACK event is the edge of a *_LOST event and has no effect of its own."""
    assert EDGE_EVENTS
    for event in EDGE_EVENTS:
        spec = EVENTS[event]
        assert spec.edge_of is not None
        assert spec.edge_of.value.endswith("_lost")
        assert spec.effect is Effect.NONE


def test_texts_fit_a_statustext() -> None:
    """Every event's text is short enough to go into a 50-character STATUSTEXT with context."""
    assert all(0 < len(spec.text) <= 24 for spec in EVENTS.values())


def test_by_priority_orders_highest_first() -> None:
    """by_priority puts the most important event first."""
    assert (
        by_priority({Event.PATH_CLEAR, Event.NOT_FLYING, Event.THREAT_AVOID})[0] is Event.NOT_FLYING
    )
