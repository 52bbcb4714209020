"""The one error type every jaxslam reader raises for bad input."""

from __future__ import annotations

import os


class DataFormatError(ValueError):
    """Bad input data, reported as ``FILE:LINE: what was expected``.

    Readers raise only this for malformed content (never IndexError/KeyError/UnicodeError...), and
    never return a partial result. ``path`` and ``line`` (1-based, or ``None`` for whole-file
    problems such as an empty file) are kept as attributes. The CLI maps it to exit code 1.
    """

    def __init__(self, path: str | os.PathLike[str] | None, line: int | None, message: str):
        self.path = None if path is None else os.fspath(path)
        self.line = line
        self.message = message
        where = self.path if self.path is not None else "<input>"
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {message}")
