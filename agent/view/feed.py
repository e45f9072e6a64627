"""How the view is fed: a bounded drop-oldest queue of Steps that never blocks its producer.

:class:`StepQueue` is the back-pressure policy of every view, in the process that draws
(:class:`agent.view.viewer.RerunView`) and in the agent that hands steps to a view process
(:class:`agent.view.process.ViewProcess`): :meth:`StepQueue.put` appends and returns at once;
when the queue is full the oldest step goes, counted in :attr:`StepQueue.dropped`, but its alerts,
data-quality changes and latest levels are kept in their own bounded queue (``events_max``), so
the text logs and the 3D colours survive a stall. No rerun import here.
"""

from __future__ import annotations

import collections
import threading
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the view process draws plain copies (agent.view.plain)
    from agent.monitor.alerts import AlertEvent
    from agent.monitor.pipeline import Step
    from agent.monitor.quality import QualityChange


def worth_drawing(step: Step) -> bool:
    return bool(step.series or step.levels or step.spectra or step.alerts or step.quality
                or step.accel)  # fmt: skip


def _weight(step: Step) -> int:
    """A step's share of the queue's bound: the blocks it is the step of (a step of a read of
    21 channels holds what 21 steps of one block did), at least 1."""
    return max(1, step.blocks)


class StepQueue:
    """Bounded drop-oldest queue of steps plus the events and levels of dropped ones.

    ``max_steps`` bounds the queue in steps of one block: a step of several blocks
    (``Step.blocks``, a read) counts as that many. ``cond`` is the condition variable guarding
    it (shared with the consumer's own state).
    """

    def __init__(self, max_steps: int, events_max: int, cond: threading.Condition | None = None):
        self.cond = cond or threading.Condition()
        self.max_steps = max(1, int(max_steps))
        self.steps: collections.deque[Step] = collections.deque()
        self._held = 0  # total weight of the steps queued
        self.events: collections.deque[AlertEvent | QualityChange] = collections.deque(
            maxlen=int(events_max)
        )
        self.kept_levels: dict[str, Any] = {}
        self.submitted = 0
        self.dropped = 0  # steps dropped (queue full, closed, or no consumer)
        self.events_dropped = 0  # alerts/quality changes lost beyond events_max
        self.closed = False

    def put(self, step: Step) -> None:
        """Queue ``step`` and return at once; drop the oldest when full (its events are kept).
        Steps with nothing to draw are ignored."""
        if not worth_drawing(step):
            return
        with self.cond:
            self.submitted += 1
            if self.closed:
                self.dropped += 1
                return
            w = _weight(step)
            while self.steps and self._held + w > self.max_steps:
                old = self.steps.popleft()
                self._held -= _weight(old)
                self.keep_events(old)
                self.dropped += 1
            self.steps.append(step)
            self._held += w
            self.cond.notify()

    def keep_events(self, step: Step) -> None:
        """Keep what must survive a dropped step (caller holds ``cond``)."""
        for ev in [*step.alerts, *step.quality]:
            if len(self.events) == self.events.maxlen:
                self.events_dropped += 1
            self.events.append(ev)
        self.kept_levels.update(step.levels)  # the latest level per channel survives a drop

    def put_kept(self, events: list, levels: dict[str, Any]) -> None:
        """Take the kept events and levels of steps dropped upstream (by a view process's
        agent-side queue), under the same bound."""
        with self.cond:
            for ev in events:
                if len(self.events) == self.events.maxlen:
                    self.events_dropped += 1
                self.events.append(ev)
            self.kept_levels.update(levels)
            self.cond.notify()

    def pending(self) -> bool:
        return bool(self.steps or self.events)

    def take(
        self, max_steps: int | None = None
    ) -> tuple[list[Step], list[AlertEvent | QualityChange], dict[str, Any]]:
        """What is queued, oldest first (at most ``max_steps`` steps): (steps, kept events, kept
        levels); caller holds ``cond``."""
        if max_steps is None or max_steps >= len(self.steps):
            batch = list(self.steps)
            self.steps.clear()
            self._held = 0
        else:
            batch = [self.steps.popleft() for _ in range(max_steps)]
            self._held -= sum(_weight(s) for s in batch)
        events = list(self.events)
        self.events.clear()
        kept, self.kept_levels = self.kept_levels, {}
        return batch, events, kept

    def discard(self) -> None:
        """Count everything queued as dropped (no consumer); caller holds ``cond``."""
        self.dropped += len(self.steps)
        self.events_dropped += len(self.events)
        self.steps.clear()
        self._held = 0
        self.events.clear()
        self.kept_levels = {}
