"""The help formatter of every ``siloquake`` command: each default said once, in words."""

from __future__ import annotations

import argparse
import re


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` only where the help text does not already say the default and
    where X means something (not None, False or an empty list: those help texts say in words
    what happens without the option)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text or action.default in (None, False, [], argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)


# argparse reads "-4.55e6" as an option (its negative-number pattern has no exponent) and then
# says "expected one argument"; with this one the value reaches the option's own range check.
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$", re.IGNORECASE)


def allow_negative_numbers(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Let option values like ``-4.55e6`` or ``-1e-3`` through to the option (no option of
    ours looks like a number, so nothing is shadowed)."""
    parser._negative_number_matcher = _NEGATIVE_NUMBER
    return parser
