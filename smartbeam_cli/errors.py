"""One family of errors, mapped by the CLI to exit code 2 and a one-line message."""

from __future__ import annotations


def _short(text: str, limit: int = 240) -> str:
    """A path or key of a user's, shortened in the middle past ``limit`` characters."""
    if len(text) <= limit:
        return text
    return f"{text[:limit - 60]}...({len(text) - limit + 20:,} characters)...{text[-40:]}"


def _printable(text: str) -> str:
    # Keys and paths come from user files: escape control characters (a newline or a
    # record separator in a YAML key must not break the message into two lines).
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class SmartbeamError(Exception):
    """Base of every error smartbeam reports to a user (bad input, bad design)."""

    def __init__(self, reason: str, *, source: str | None = None, key: str | None = None,
                 details: list[str] | None = None):
        self.reason = reason
        self.source = source
        self.key = key
        #: The separate errors ``reason`` joins (a file with several invalid keys), if more
        #: than one: the CLI prints one line each.
        self.details = list(details) if details and len(details) > 1 else None
        super().__init__(self.one_line())

    def one_line(self) -> str:
        """Return ``file: key: reason`` with the parts that are known."""
        parts = [_short(p) for p in (self.source, self.key) if p]
        return _printable(": ".join([*parts, _short(self.reason, 2000)]))

    def located(self, source: str | None = None, key: str | None = None) -> SmartbeamError:
        """Return a copy that names ``source`` and ``key`` where this one does not."""
        return type(self)(self.reason, source=self.source or source, key=self.key or key,
                          details=self.details)

    def lines(self) -> list[str]:
        """The error as printed: one line, or a count and then one line per error."""
        if not self.details:
            return [self.one_line()]
        head = SmartbeamError(f"{len(self.details)} errors:", source=self.source,
                              key=self.key).one_line()
        return [head, *(f"  {_printable(d)}" for d in self.details)]


class ScenarioError(SmartbeamError):
    """The scenario file is missing, malformed, or holds an invalid value."""


class DesignError(SmartbeamError):
    """A design fails a hard check (existence condition, instability, singular gain)."""


class SimulationError(SmartbeamError):
    """A run became non-finite or left its bound; names the sample, time and block."""


class OutputError(SmartbeamError):
    """A result could not be written (the folder is a file, not writable, disk full)."""


def memory_limit() -> int:
    """Bytes a command may plan to allocate: ``SMARTBEAM_MAX_MEMORY_GB`` GiB (default 4)."""
    import os

    text = os.environ.get("SMARTBEAM_MAX_MEMORY_GB", "4")
    try:
        gib = float(text)
    except ValueError:
        raise SmartbeamError(f"must be a number of GiB, got {text!r}",
                             source="SMARTBEAM_MAX_MEMORY_GB") from None
    if not (gib > 0 and gib < 2**40):
        raise SmartbeamError(f"must be a finite number of GiB > 0, got {text!r}",
                             source="SMARTBEAM_MAX_MEMORY_GB")
    return int(gib * 2**30)


def check_memory(needed: float, what: str, source: str | None = None) -> None:
    """Refuse, before allocating, work estimated to need more than :func:`memory_limit`."""
    limit = memory_limit()
    if needed > limit:
        raise SmartbeamError(f"{what} would need about {needed / 2**30:.3g} GiB, more than the "
                             f"limit of {limit / 2**30:.3g} GiB (set SMARTBEAM_MAX_MEMORY_GB to "
                             "raise it)", source=source)
