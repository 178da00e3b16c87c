"""User-facing errors.

Anything the user can fix (a wrong path, a bad setting, a file of the wrong kind) is raised as
:class:`PihError`; the CLI prints its message as one line and exits with status 2. Everything
else is a bug and keeps its traceback.
"""

from __future__ import annotations


class PihError(Exception):
    """An error caused by input the user controls; its message says what to do."""

    exit_code = 2


class RenderingUnavailable(PihError):
    """No working headless OpenGL backend (EGL or OSMesa) could be created."""


def is_integer(value: object) -> bool:
    """Whether a setting is a whole number a user meant as one: a Python or numpy integer, not a
    bool (nor a float, however whole)."""
    import numbers

    return isinstance(value, numbers.Integral) and not isinstance(value, bool)
