"""Shared helpers for line-oriented text readers (NumPy/Python only, never traced).

Small and stable on purpose: other readers import these. Every helper reports bad input as a
:class:`~jaxslam.io.DataFormatError` carrying ``FILE:LINE``.

- :func:`read_lines` reads a file (``.gz`` transparently) and decodes it as strict UTF-8.
- :func:`iter_tokens` yields ``(lineno, tokens)`` for the non-empty, non-comment lines.
- :func:`parse_float` / :func:`parse_int` convert one token, naming what was expected.
"""

from __future__ import annotations

import gzip
import math
import os
from collections.abc import Iterable, Iterator, Sequence

from ._errors import DataFormatError

__all__ = ["expect_fields", "iter_tokens", "parse_float", "parse_int", "read_lines"]


def read_lines(path: str | os.PathLike[str]) -> list[str]:
    """Read a text file into lines (without line terminators).

    Files ending in ``.gz`` are decompressed. The content must be UTF-8 (ASCII is); undecodable
    bytes, NUL bytes or a corrupt gzip stream raise :class:`DataFormatError` with the line number
    where the problem is. ``FileNotFoundError``/``PermissionError`` propagate unchanged (they are
    not malformed content).
    """
    name = os.fspath(path)
    if name.endswith(".gz"):
        try:
            with gzip.open(name, "rb") as f:
                data = f.read()
        except (OSError, EOFError) as e:
            if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError)):
                raise
            raise DataFormatError(name, None, f"not a valid gzip file ({e})") from None
    else:
        with open(name, "rb") as f:
            data = f.read()
    return decode_lines(data, name)


def decode_lines(data: bytes, path: str | os.PathLike[str] | None) -> list[str]:
    """Decode ``data`` as strict UTF-8 and split it into lines (``\\n``, ``\\r\\n`` or ``\\r``)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise DataFormatError(
            path, line, f"undecodable byte 0x{data[e.start]:02x} (the file must be UTF-8 text)"
        ) from None
    nul = text.find("\x00")
    if nul >= 0:
        raise DataFormatError(path, text.count("\n", 0, nul) + 1, "NUL byte in a text file")
    return text.splitlines()


def iter_tokens(lines: Iterable[str], comment: str = "#") -> Iterator[tuple[int, list[str]]]:
    """Yield ``(lineno, tokens)`` for every line that is not blank and not a comment.

    ``lineno`` is 1-based. Tokens are split on any whitespace. A line whose first non-blank
    character starts ``comment`` is skipped (pass ``comment=""`` to skip nothing).
    """
    for lineno, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens:
            continue
        if comment and tokens[0].startswith(comment):
            continue
        yield lineno, tokens


def expect_fields(
    tokens: Sequence[str], count: int, path: str | os.PathLike[str] | None, lineno: int, what: str
) -> None:
    """Raise unless the line has exactly ``count`` tokens (the tag included)."""
    if len(tokens) != count:
        raise DataFormatError(
            path,
            lineno,
            f"{tokens[0]} line: expected {count} fields ({what}), got {len(tokens)}",
        )


def parse_float(tok: str, path: str | os.PathLike[str] | None, lineno: int, what: str) -> float:
    """Parse a finite float; ``nan``/``inf`` and non-numbers raise :class:`DataFormatError`."""
    try:
        value = float(tok)
    except ValueError:
        raise DataFormatError(path, lineno, f"expected a number for {what}, got {tok!r}") from None
    if not math.isfinite(value):
        raise DataFormatError(path, lineno, f"expected a finite number for {what}, got {tok!r}")
    return value


def parse_int(
    tok: str,
    path: str | os.PathLike[str] | None,
    lineno: int,
    what: str,
    *,
    min_value: int | None = None,
) -> int:
    """Parse a decimal integer (optional sign, digits only: ``1.0`` and ``1e3`` are rejected)."""
    body = tok[1:] if tok[:1] in "+-" else tok
    if not (body.isascii() and body.isdigit()):
        raise DataFormatError(path, lineno, f"expected an integer for {what}, got {tok!r}")
    value = int(tok)
    if min_value is not None and value < min_value:
        raise DataFormatError(path, lineno, f"expected {what} >= {min_value}, got {value}")
    return value
