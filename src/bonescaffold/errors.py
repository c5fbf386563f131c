"""The one exception type users see: a clear, one-line message naming the file and the problem."""

from __future__ import annotations

from pathlib import Path


class BonescaffoldError(Exception):
    """A user-facing error. The CLI prints ``str(err)`` on one line and exits non-zero."""

    def __init__(
        self, message: str, path: str | Path | None = None, *, key: str | None = None
    ) -> None:
        self.path = None if path is None else Path(path)
        self.key = key  # the parameter to change, relative to the step's recipe table
        self.full_key = key  # the same key from the recipe's root (set by :meth:`in_stage`)
        self.where: str | None = None  # set by :meth:`in_stage`
        self.text = " ".join(str(message).split())  # one line, always
        super().__init__(f"{self.path}: {self.text}" if self.path is not None else self.text)

    def in_stage(self, where: str, table: str = "") -> BonescaffoldError:
        """The same refusal, saying which body and step it came from and the recipe key to
        change (``table`` + this error's ``key``), e.g. ``body a, flange 0: key
        flange.0.line: ...``. An error that already says so is returned as it is."""
        if self.where is not None:
            return self
        full = ".".join(k for k in (table, self.key) if k)
        names_key = "key " in self.text
        head = f"{where}: " + (f"key {full}: " if full and not names_key else "")
        out = type(self).__new__(type(self))
        BonescaffoldError.__init__(out, head + self.text, self.path, key=self.key)
        out.where = where
        out.full_key = full or None
        return out


class InputError(BonescaffoldError):
    """The input file (mesh, volume, recipe) is missing, unreadable or invalid."""


class ParameterError(BonescaffoldError):
    """A parameter value is impossible (voxel <= 0, NaN angle, radius 0, ...)."""


class ResourceError(BonescaffoldError):
    """The request would need more memory (or time) than is reasonable; says how much."""
