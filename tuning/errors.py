"""The errors a user can cause: the command line reports them in one line, with exit code 2.

Every error of the toolkit's edge that names a problem with what the user gave (arguments,
config, gain files, output paths) derives from :class:`UserError`; :func:`tuning.cli.main`
catches that base (with :class:`dobjax.design.DesignError`, the library's refusal of a design,
and ``OSError``), so any other exception, a bug, keeps its traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable


class UserError(Exception):
    """A problem with what the user asked for; the message says what, in one line."""

    #: The command's exit status for it (:func:`report`).
    exit_code = 2


class UsageError(UserError, ValueError):
    """A bad command-line argument or output path."""


def report(prog: str, work: Callable[[], int]) -> int:
    """The exit status of a command's ``work``: a :class:`UserError` (its ``exit_code``), a
    :class:`dobjax.design.DesignError` or an ``OSError`` (exit 2) is one line on stderr after
    ``prog: error:``; an interrupt is exit 130; any other exception, a bug, keeps its
    traceback."""
    from dobjax.design import DesignError

    try:
        return work()
    except (UserError, DesignError, OSError) as e:
        print(f"{prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
