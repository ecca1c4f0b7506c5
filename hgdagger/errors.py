"""The one exception root of hgdagger.

`UsageError` is bad input from the user: the CLI prints its message as one line and exits with 2.
Anything else that escapes is an internal error (exit 1).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class HgdaggerError(Exception):
    """Base class of every error hgdagger raises on purpose."""


class UsageError(HgdaggerError):
    """Bad input: the message says what is wrong and how to mend it."""


def unknown_name(kind: str, name: str, valid: Iterable[str]) -> UsageError:
    """A UsageError for an unknown name, with a "did you mean" and the valid options."""
    options = sorted(valid)
    close = difflib.get_close_matches(name, options, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return UsageError(f"unknown {kind} {name!r}.{hint} Valid: {', '.join(options)}.")
