"""Shared helpers for line-oriented text readers (NumPy/Python only, never traced).

Small and stable on purpose: other readers import these. Every helper reports bad input as a
:class:`~jaxslam.io.DataFormatError` carrying ``FILE:LINE``.

- :func:`read_lines` reads a file (``.gz`` transparently) and decodes it as strict UTF-8.
- :func:`iter_tokens` yields ``(lineno, tokens)`` for the non-empty, non-comment lines.
- :func:`parse_float` / :func:`parse_int` convert one token, naming what was expected;
  :func:`parse_floats` a few tokens, one name each (the pose-graph readers).
- :func:`read_text`, :func:`read_table`, :func:`parse_numbers`, :func:`strict_int` and
  :func:`check_nondecreasing`: the stricter helpers of the sensor readers (gzip detected by magic
  bytes, plain-ASCII numbers only, a missing file is a ``DataFormatError`` too).
"""

from __future__ import annotations

import gzip
import math
import os
import re
import zlib
from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from ._errors import DataFormatError

__all__ = [
    "check_nondecreasing",
    "expect_fields",
    "iter_tokens",
    "parse_float",
    "parse_floats",
    "parse_int",
    "parse_numbers",
    "read_lines",
    "read_table",
    "read_text",
    "show_token",
    "strict_int",
]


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


def parse_floats(
    toks: Sequence[str], names: Sequence[str], path: str | os.PathLike[str] | None, lineno: int
) -> list[float]:
    """:func:`parse_float` of each token, ``names[k]`` naming token ``k`` in the message."""
    return [parse_float(t, path, lineno, w) for t, w in zip(toks, names)]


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


# ---------------------------------------------------------------------------------------------
# Strict helpers of the sensor readers (_carmen, _mrclam, _relations, _tum, _bailey): gzip by
# magic bytes, a plain-ASCII number grammar, and their own (tested) error messages.
# ---------------------------------------------------------------------------------------------

# A decimal number in plain ASCII: no nan/inf, no underscores, no Unicode digits.
# Unambiguous (one way to match each token), so a failing match cannot backtrack exponentially.
_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
NUM_RE = re.compile(_NUM, re.ASCII)
NUMS_RE = re.compile(rf"{_NUM}(?: {_NUM})*", re.ASCII)
INT_RE = re.compile(r"[+-]?\d{1,15}", re.ASCII)  # at most 15 digits: exact in float64 and int64


def show_token(token: str) -> str:
    return repr(token if len(token) <= 40 else token[:37] + "...")


def read_text(path: str | os.PathLike[str], what: str) -> tuple[str, list[str]]:
    """Read a whole text file (gzip detected by its magic bytes) as UTF-8 and split it in lines.

    Every failure is a :class:`DataFormatError`: missing/unreadable file, corrupt gzip, undecodable
    bytes (with the line they are on) and a file that holds only whitespace.
    """
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            data = f.read()
    except OSError as e:
        raise DataFormatError(p, None, f"cannot read {what}: {e.strerror or e}") from None
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as e:
            raise DataFormatError(p, None, f"corrupt gzip data in {what}: {e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        msg = f"undecodable bytes in {what} (expected UTF-8 text)"
        raise DataFormatError(p, line, msg) from None
    if not text.strip():
        raise DataFormatError(p, None, f"empty file (expected {what})")
    return p, text.split("\n")


def parse_numbers(tokens: Sequence[str], path: str, line: int, what: str) -> np.ndarray:
    """Parse tokens as finite float64 numbers or raise ``FILE:LINE`` naming the bad token."""
    if not tokens:
        return np.empty(0, dtype=np.float64)
    if NUMS_RE.fullmatch(" ".join(tokens)) is None:
        for t in tokens:
            if NUM_RE.fullmatch(t) is None:
                msg = f"{what}: expected a finite number, got {show_token(t)}"
                raise DataFormatError(path, line, msg)
    out = np.array(tokens, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        bad = tokens[int(np.argmin(np.isfinite(out)))]
        raise DataFormatError(path, line, f"{what}: number {show_token(bad)} overflows float64")
    return out


def strict_int(token: str, path: str, line: int, what: str) -> int:
    if INT_RE.fullmatch(token) is None:
        raise DataFormatError(
            path, line, f"{what}: expected an integer (at most 15 digits), got {show_token(token)}"
        )
    return int(token)


def read_table(
    path: str | os.PathLike[str],
    ncols: int,
    what: str,
    columns: str,
    int_cols: Sequence[int] = (),
) -> tuple[str, np.ndarray, np.ndarray]:
    """Read a whitespace table of ``ncols`` numbers per row; blank and ``#`` lines are skipped.

    Returns ``(path, rows (K, ncols) float64, line numbers (K,))``. ``int_cols`` must be written
    as integers. Raises DataFormatError for a wrong token count, a non-numeric or non-finite token,
    or a table with no rows.
    """
    p, lines = read_text(path, what)
    toks: list[str] = []
    linenos: list[int] = []
    for i, t in iter_tokens(lines, "#"):
        if len(t) != ncols:
            raise DataFormatError(p, i, f"expected {ncols} fields ({columns}), got {len(t)}")
        toks.extend(t)
        linenos.append(i)
    if not linenos:
        raise DataFormatError(p, None, f"no data rows (expected {what}: {columns})")
    if NUMS_RE.fullmatch(" ".join(toks)) is None:
        for k, t in enumerate(toks):
            if NUM_RE.fullmatch(t) is None:
                raise DataFormatError(
                    p,
                    linenos[k // ncols],
                    f"expected a finite number ({columns}), got {show_token(t)}",
                )
    rows = np.array(toks, dtype=np.float64).reshape(-1, ncols)
    finite = np.all(np.isfinite(rows), axis=1)
    if not np.all(finite):
        raise DataFormatError(p, linenos[int(np.argmin(finite))], "number overflows float64")
    for c in int_cols:
        col = toks[c::ncols]
        for k, t in enumerate(col):
            if INT_RE.fullmatch(t) is None:
                raise DataFormatError(
                    p,
                    linenos[k],
                    f"field {c + 1} must be an integer (at most 15 digits), got {show_token(t)}",
                )
    return p, rows, np.asarray(linenos, dtype=np.int64)


def check_nondecreasing(t: np.ndarray, path: str, linenos: np.ndarray, what: str) -> None:
    if t.size > 1:
        bad = np.flatnonzero(np.diff(t) < 0)
        if bad.size:
            k = int(bad[0]) + 1
            raise DataFormatError(
                path,
                int(linenos[k]),
                f"{what} {float(t[k])!r} is earlier than the previous {float(t[k - 1])!r}",
            )
