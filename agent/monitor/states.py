"""The data-quality states (meanings in :mod:`agent.monitor.quality`), worst first.

Plain Python, so that the Rerun view process can colour quality changes without importing the
estimators.
"""

STATES = (
    "malformed",
    "silent",
    "clock",
    "fault",
    "dead",
    "flat",
    "saturated",
    "spike",
    "drift",
    "gap",
    "restarted",
    "ok",
)
BAD_STATES = frozenset(STATES[:9])  # states that make a channel unusable for estimation
