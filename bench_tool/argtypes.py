"""argparse value types shared by the bench tool's subcommands (one message
per rule, so that every command words a bad number the same way)."""

from __future__ import annotations

import argparse
from typing import Callable


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type=`` for integers ``>= minimum``.

    :param minimum: the smallest accepted value.
    :returns: a parser of the option's text that raises
        :class:`argparse.ArgumentTypeError` naming the text and the rule.
    """
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {minimum}")
        return value
    return parse
