"""The errors a user can cause: the command line reports them in one line, with exit code 2.

Every error of the toolkit's edge that names a problem with what the user gave (arguments,
config, gain files, output paths) derives from :class:`UserError`; :func:`tuning.cli.main`
catches that base (with :class:`dobjax.design.DesignError`, the library's refusal of a design,
and ``OSError``), so any other exception, a bug, keeps its traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with what the user asked for; the message says what, in one line."""


class UsageError(UserError, ValueError):
    """A bad command-line argument or output path."""
