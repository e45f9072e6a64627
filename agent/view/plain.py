"""What the agent hands its view process: Steps as plain data (builtins and numpy arrays).

A pickled :class:`agent.monitor.pipeline.Step` makes the unpickling process import the classes
it is made of, and with them the estimators (pipeline, levels, quality, the Hilbert-Huang
engine: numba and scipy.signal, ~100 MB of the view child's memory). :func:`to_plain` flattens
the steps, kept events and kept levels on the agent side (each dataclass as its field dict, so
a field added to one travels without a change here); :func:`from_plain` gives the child objects
with the attribute names :mod:`agent.view.draw` reads. Alerts come back as
:class:`agent.monitor.alerts.AlertEvent` (a pure-Python class the drawing tells apart from
quality changes). No rerun and no estimator import here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, NamedTuple

from agent.monitor.alerts import AlertEvent


class ViewBlock(NamedTuple):
    """The part of an accelerometer block the view draws (its envelope)."""

    channel_id: str
    sample_rate_hz: float
    t0_ns: int
    end_ns: int
    samples: Any  # (n,) array


@dataclass
class ViewStep:
    """A Step as the view process sees it (same attribute names, plain objects)."""

    series: list = field(default_factory=list)
    levels: dict = field(default_factory=dict)
    spectra: list = field(default_factory=list)
    alerts: list = field(default_factory=list)
    quality: list = field(default_factory=list)
    accel: list = field(default_factory=list)
    blocks: int = 0


def _event(ev: Any) -> tuple[str, dict]:
    if isinstance(ev, AlertEvent):
        d = dict(vars(ev))
        d["severity"] = int(d["severity"])
        return "alert", d
    return "quality", dict(vars(ev))


def _step(step: Any) -> dict:
    return {
        "series": [vars(s) for s in step.series],
        "levels": {cid: vars(lv) for cid, lv in step.levels.items()},
        "spectra": [(cid, vars(res)) for cid, res in step.spectra],
        "alerts": [_event(e) for e in step.alerts],
        "quality": [_event(q) for q in step.quality],
        "accel": [(b.channel_id, b.sample_rate_hz, b.t0_ns, b.end_ns, b.samples)
                  for b in step.accel],
        "blocks": step.blocks,
    }  # fmt: skip


def to_plain(steps: list, events: list, kept: dict) -> tuple[list, list, dict]:
    """(steps, kept events, kept levels) of :meth:`agent.view.feed.StepQueue.take` as builtins
    and arrays only."""
    return (
        [_step(s) for s in steps],
        [_event(e) for e in events],
        {cid: vars(lv) for cid, lv in kept.items()},
    )


def _unevent(tagged: tuple[str, dict]) -> Any:
    kind, d = tagged
    return AlertEvent(**d) if kind == "alert" else SimpleNamespace(**d)


def from_plain(steps: list, events: list, kept: dict) -> tuple[list[ViewStep], list, dict]:
    """The inverse of :func:`to_plain`, in the view process."""
    out = [
        ViewStep(
            series=[SimpleNamespace(**s) for s in d["series"]],
            levels={cid: SimpleNamespace(**lv) for cid, lv in d["levels"].items()},
            spectra=[(cid, SimpleNamespace(**r)) for cid, r in d["spectra"]],
            alerts=[_unevent(e) for e in d["alerts"]],
            quality=[_unevent(q) for q in d["quality"]],
            accel=[ViewBlock(*b) for b in d["accel"]],
            blocks=d["blocks"],
        )
        for d in steps
    ]
    return out, [_unevent(e) for e in events], {c: SimpleNamespace(**v) for c, v in kept.items()}
