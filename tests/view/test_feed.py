"""The view's drop-oldest queue is bounded in blocks, whatever steps they came in."""

from __future__ import annotations

from agent.monitor.pipeline import Step
from agent.monitor.quality import QualityChange
from agent.view.feed import StepQueue


def test_a_step_of_a_read_counts_as_its_blocks():
    q = StepQueue(max_steps=42, events_max=10)
    for k in range(3):  # three reads of 21 blocks: two fit
        change = QualityChange(0.1 * k, f"silo/tlo1/ni/SN{k}", "ok", "gap", "")
        q.put(Step(quality=[change], blocks=21))
    assert len(q.steps) == 2 and q.dropped == 1
    assert [e.key for e in q.events] == ["silo/tlo1/ni/SN0"]  # the dropped one's change kept
    for _ in range(21):  # steps of one block each count one
        q.put(Step(quality=[change], blocks=1))
    assert len(q.steps) == 22 and q.dropped == 2
    steps, _, _ = q.take(max_steps=1)
    assert steps[0].blocks == 21
    q.put(Step(quality=[change], blocks=21))  # room again for a read
    assert q.dropped == 2
