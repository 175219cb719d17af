"""Exceptions raised for bad user input.

:class:`InputError` is a :class:`ValueError` whose message is one line saying what was expected,
what arrived and how to fix it. The CLI prints it without a traceback and exits with status 2;
library callers can catch it like any ``ValueError``.
"""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """A user-facing error: bad file, bad layout, bad option value.

    Example:
        >>> raise InputError("expected a PFM header 'Pf' or 'PF' in 'gt.pfm', got 'P6'")
        Traceback (most recent call last):
        ...
        crfstereo.errors.InputError: expected a PFM header 'Pf' or 'PF' in 'gt.pfm', got 'P6'
    """
