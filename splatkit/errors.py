"""The errors splatkit raises for bad input: one base class, a few plain kinds.

Every failure caused by what the user gave (a file, a folder, an option) raises a subclass of
:class:`SplatkitError` whose message names the file or option and says what to do. The CLI prints
that message without a traceback. Each kind also derives from the builtin exception a Python user
would expect (``ValueError``, ``FileNotFoundError``), so ``except ValueError`` keeps working.
"""

from __future__ import annotations


class SplatkitError(Exception):
    """Base class of every error caused by the user's input or options."""


class ConfigError(SplatkitError, ValueError):
    """An option or configuration field has a value splatkit cannot use (the message names it)."""


class InputError(SplatkitError, ValueError):
    """An input file or folder exists but its content cannot be used (corrupt, inconsistent, empty)."""


class MissingInputError(SplatkitError, FileNotFoundError):
    """A file or folder the run needs does not exist."""


class RunLockedError(SplatkitError, RuntimeError):
    """Another live process holds the run folder."""


class DiskError(SplatkitError, OSError):
    """A file could not be written (disk full, no permission); earlier files are left intact."""


__all__ = ["SplatkitError", "ConfigError", "InputError", "MissingInputError", "RunLockedError", "DiskError"]
