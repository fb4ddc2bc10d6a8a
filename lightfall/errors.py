"""User-facing errors.

Every mistake a user can make (a bad size, an unknown fluid, a malformed scene) raises
:class:`LightfallError` with one line that names the parameter, the value and what is allowed.
The command line prints that line and exits non-zero; it never shows a traceback for one.
"""

from __future__ import annotations

import math


class LightfallError(ValueError):
    """A user mistake: the message is one line naming the field, the value and what is allowed."""


def require_finite(name: str, value) -> float:
    """Return ``value`` as a float, or raise if it is not a finite real number."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise LightfallError(f"{name}: {value!r} is not a number; a finite real number is required") from None
    if isinstance(value, bool) or not math.isfinite(x):
        raise LightfallError(f"{name}: {value!r} is not a finite number; a finite real number is required")
    return x


def require_positive(name: str, value) -> float:
    """Return ``value`` as a float, or raise if it is not finite and > 0."""
    x = require_finite(name, value)
    if x <= 0.0:
        raise LightfallError(f"{name}: {value!r} must be > 0")
    return x
