"""The ``ovs`` command line's argument types and option-table entries (standard library
only, as :mod:`ovs_jax.cli`): each type parses one value or raises
``argparse.ArgumentTypeError`` with the rule it broke."""

from __future__ import annotations

import argparse
import math

__all__ = [
    "at_least",
    "choice",
    "devices",
    "float_above",
    "iterations",
    "latency",
    "non_negative_float",
    "opt",
    "positive",
    "positive_float",
    "tuner_trials",
    "vehicle_spec",
    "word_or_count",
    "workers",
]


def word_or_count(word: str, count: str = "a count"):
    """An argument type: the keyword ``word`` (returned as is) or an integer ≥ 1."""

    def parse(text: str):
        if text == word:
            return text
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be {word!r} or {count} >= 1, got {text!r}"
            ) from None
        if n < 1:
            raise argparse.ArgumentTypeError(f"must be {word!r} or {count} >= 1, got {n}")
        return n

    parse.__name__ = f"{word!r} or {count} >= 1"
    return parse


devices = word_or_count("all")  # --devices: 'all' or a positive count
workers = word_or_count("auto")  # --workers: 'auto' or a count >= 1
iterations = word_or_count("converge", "an integer")  # a real-time iteration budget
iterations.__name__ = "'converge' or K >= 1"


def at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {n}")
        return n

    parse.__name__ = f"integer >= {minimum}"
    return parse


def vehicle_spec(text: str) -> str:
    """``--vehicle``: 'quadrotor', 'car' or 'package.module:ClassName' (checked here for
    its form; the module is imported when the command runs)."""
    if text in ("quadrotor", "car"):
        return text
    module, sep, name = text.partition(":")
    if not sep or not module or not name.isidentifier():
        raise argparse.ArgumentTypeError(
            f"must be 'quadrotor', 'car' or 'package.module:ClassName', got {text!r}"
        )
    return text


def float_above(zero_allowed: bool):
    """An argument type: a finite number > 0 (or >= 0 when ``zero_allowed``)."""
    sign = ">=" if zero_allowed else ">"

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not (math.isfinite(x) and (x > 0 or (zero_allowed and x == 0))):
            raise argparse.ArgumentTypeError(f"must be finite and {sign} 0, got {text}")
        return x

    return parse


non_negative_float, positive_float = float_above(True), float_above(False)


def latency(text: str):
    """``--latency``: 'measured' (returned as is) or a lead [s] >= 0."""
    return text if text == "measured" else non_negative_float(text)


latency.__name__ = "'measured' or seconds >= 0"


positive = at_least(1)


def tuner_trials(text: str) -> tuple[str, int]:
    """``--tuner-trials``: ``TUNER=N``, a tuner's own trial budget (N >= 1), as the
    pair ``(TUNER, N)`` (whether TUNER runs is checked with the other options)."""
    name, sep, count = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"must be TUNER=N (e.g. gradient=64), got {text!r}")
    return name, positive(count)


tuner_trials.__name__ = "TUNER=N"


def choice(flag: str, help: str, choices: tuple) -> tuple:
    """An option of a table below taking one of ``choices``, the first the default."""
    return opt(flag, f"{help} ({' or '.join(choices)}; default {choices[0]})",
                choices=choices, default=choices[0])  # fmt: skip


def opt(flags, help: str, **kwargs) -> tuple:
    """One option of a table below: ``(flags, add_argument keyword arguments)``."""
    return ((flags,) if isinstance(flags, str) else tuple(flags)), {**kwargs, "help": help}
