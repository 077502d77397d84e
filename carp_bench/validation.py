"""Checks of arguments that many parts of the package take: one check, one message.

Bad input gets a ``ValueError`` naming the parameter and the values it allows.
"""

from __future__ import annotations

import numpy as np

__all__ = ["positive_int", "nonnegative_int", "paired_episodes", "check_bool", "distinct"]


def _int_at_least(value, minimum: int) -> bool:
    """Whether ``value`` is an int or a numpy integer (not a bool) of at least ``minimum``."""
    return (not isinstance(value, bool) and isinstance(value, (int, np.integer))
            and value >= minimum)


def positive_int(value, name: str, *, none_means: str | None = None) -> int | None:
    """``value`` (an int or a numpy integer, not a bool) as an int >= 1; with
    ``none_means``, None is allowed too and returned as is (the error says what it means:
    ``"for every episode"``). Otherwise a ``ValueError`` naming ``name`` and the allowed
    values."""
    if value is None and none_means is not None:
        return None
    if not _int_at_least(value, 1):
        allowed = "an int >= 1" + (f", or None {none_means}" if none_means else "")
        raise ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")
    return int(value)


def nonnegative_int(value, name: str, *, note: str = "") -> int:
    """``value`` (an int or a numpy integer, not a bool) as an int >= 0, else a
    ``ValueError`` naming ``name``; ``note`` follows the allowed values (``" (0: no
    breaks)"``)."""
    if not _int_at_least(value, 0):
        raise ValueError(f"{name}={value!r} is invalid; allowed: an int >= 0{note}")
    return int(value)


def paired_episodes(episodes, why: str) -> int:
    """``episodes`` of a paired difference with an interval: two or more (one episode has
    no spread, its interval would be ``± nan``); ``why`` says which difference."""
    if not _int_at_least(episodes, 2):
        raise ValueError(f"episodes={episodes!r} is invalid{why}; allowed: 2 episodes or more")
    return int(episodes)


def check_bool(value, name: str) -> bool:
    """``value`` of a boolean option as a bool: ``True`` or ``False`` (a numpy bool too).
    Anything else is a ``ValueError`` naming ``name``, never read by its truth value (the
    string ``"False"`` would be true)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"{name}={value!r} is invalid; allowed: True or False")


def distinct(values, name: str, each: str) -> list:
    """``values`` (hold lengths, seeds, rates, policies ...) as a list, else a
    ``ValueError`` naming ``name`` and the values given more than once: a run of each value
    given twice repeats the same episodes or training run, and a summary over them counts
    the copies as new (a mean over hold lengths weighs a repeated one twice, an interval
    narrows; two training jobs of one seed write the same folder)."""
    values = [v.item() if isinstance(v, np.generic) else v for v in values]
    twice = list(dict.fromkeys(v for i, v in enumerate(values) if v in values[:i]))
    if twice:
        raise ValueError(f"{name}={values!r} has {', '.join(map(repr, twice))} more than "
                         f"once; allowed: each {each} once")
    return values
