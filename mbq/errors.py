"""The mbq error hierarchy.

Core modules raise these; the CLI turns each into one line on stderr and exit code 1.
Every message says what is wrong and, where possible, how to fix it.
"""

from __future__ import annotations


class MbqError(Exception):
    """Base class of every error mbq reports to a user."""


class ConfigError(MbqError):
    """A configuration value, file or option is invalid."""


class UnknownNameError(MbqError):
    """A variant, budget, model, run or study name is not known.

    The message lists the valid names.
    """

    def __init__(self, kind: str, name: str, valid: list[str] | tuple[str, ...], hint: str = ""):
        self.kind, self.name, self.valid = kind, name, list(valid)
        shown = ", ".join(self.valid[:40]) + (" ..." if len(self.valid) > 40 else "")
        msg = f"unknown {kind} {name!r}; valid: {shown or '(none)'}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)


class NoMatch(MbqError):
    """Names that exist matched no stored result: not a mistake. The CLI prints the message (it starts
    "no runs match") and exits 0, where an unknown name (UnknownNameError) is an error."""


class InputError(MbqError):
    """User-supplied data (a file, a state, a number) is malformed or out of range."""


class IntegrityError(MbqError):
    """A stored artifact, checkpoint or registry fails its integrity check (hash, format)."""


class RegistryError(MbqError):
    """The SQLite registry cannot be opened, read or written safely."""


class ResourceError(MbqError):
    """The machine ran out of a resource (device memory); the message says which setting to lower."""


class UnsafePickleError(IntegrityError):
    """A pickle asked for a class or callable outside the allow-list."""


class Interrupted(MbqError):
    """Work was stopped by the user (Ctrl-C); what finished is committed."""
