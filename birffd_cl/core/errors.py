"""Errors that say what went wrong and, apart, what to do about it.

A :class:`HintedError` keeps its `message` (what is wrong) and its `hint` (what to do, in
the Python API's terms) apart; `str(exc)` is ``"message; hint"``. Where the advice names
options, `cli_hint` says it in the `birffd` command line's terms (`--backend numpy` for
`backend='numpy'`). The command line prints ``message; cli_hint`` (or the `hint` where
there is no `cli_hint`) and never edits an error's text (`apps.cli_common.error_text`).

Classes set either as a default; raise sites pass them as keywords, which win.
"""

from __future__ import annotations

__all__ = ["HintedError"]


class HintedError(Exception):
    """An error the user can fix, with an optional hint (see the module docstring)."""

    hint: str | None = None
    """What to do about it, for a caller of the library (None: no advice)."""
    cli_hint: str | None = None
    """The same advice for the command line, where its wording differs (None: `hint`)."""

    def __init__(
        self, message: object = "", *, hint: str | None = None, cli_hint: str | None = None
    ) -> None:
        super().__init__(message)
        self.message = str(message)
        if hint is not None:
            self.hint = hint
        if cli_hint is not None:
            self.cli_hint = cli_hint

    def __str__(self) -> str:
        return f"{self.message}; {self.hint}" if self.hint else self.message
