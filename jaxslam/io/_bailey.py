"""Tim Bailey's EKF-SLAM/FastSLAM simulator maps (the ``example_*.mat`` files, plain text).

NumPy only, never traced.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ._errors import DataFormatError
from ._text import (
    parse_numbers as _floats,
    read_text as _read_lines,
    show_token as _show,
    strict_int as _int,
)

_BLOCKS = {"lm": "landmarks", "wp": "waypoints"}


@dataclass(frozen=True, eq=False)
class BaileyMap:
    """A simulator map.

    Attributes:
        landmarks: ``(N, 2)`` landmark positions ``[x, y]`` in metres.
        waypoints: ``(M, 2)`` waypoints ``[x, y]`` in metres, in the order the vehicle visits them.
    """

    landmarks: np.ndarray
    waypoints: np.ndarray


def read_bailey_map(path: str | os.PathLike[str]) -> BaileyMap:
    """Read a Bailey simulator map: blocks ``TYPE COLUMNS ROWS`` then ``ROWS`` lines of numbers.

    The files (despite their ``.mat`` name) are text: a comment ``#type columns rows``, then
    ``lm 2 N`` followed by N rows ``x y`` and ``wp 2 M`` followed by M rows ``x y`` (checked on
    every file shipped: the header counts rows of two columns, nothing is transposed). Blank and
    ``#`` lines may separate blocks. Both blocks are required, each once, with 2 columns; an unknown
    block type, a row count that disagrees with the rows present, or a bad number is a
    ``FILE:LINE`` :class:`DataFormatError`.
    """
    p, lines = _read_lines(path, "a Bailey simulator map")
    blocks: dict[str, np.ndarray] = {}
    i, n = 0, len(lines)
    while i < n:
        t = lines[i].split()
        i += 1
        if not t or t[0].startswith("#"):
            continue
        hdr = i
        if len(t) != 3 or t[0] not in _BLOCKS:
            raise DataFormatError(
                p,
                hdr,
                f"expected a block header 'lm 2 N' or 'wp 2 M', "
                f"got {_show(lines[hdr - 1].strip())}",
            )
        kind = t[0]
        if kind in blocks:
            raise DataFormatError(p, hdr, f"second '{kind}' block")
        cols = _int(t[1], p, hdr, f"{kind} column count")
        rows = _int(t[2], p, hdr, f"{kind} row count")
        if cols != 2:
            raise DataFormatError(p, hdr, f"{kind} block must have 2 columns (x y), got {cols}")
        if rows < 0:
            raise DataFormatError(p, hdr, f"{kind} row count must be non-negative, got {rows}")
        vals: list[np.ndarray] = []
        for r in range(rows):
            if i >= n or not lines[i].split():
                raise DataFormatError(
                    p, i + 1 if i < n else i, f"{kind} block declares {rows} rows but has only {r}"
                )
            tok = lines[i].split()
            i += 1
            if len(tok) != 2:
                msg = f"{kind} row: expected 2 numbers (x y), got {len(tok)} fields"
                raise DataFormatError(p, i, msg)
            vals.append(_floats(tok, p, i, f"{kind} row"))
        blocks[kind] = np.stack(vals) if vals else np.empty((0, 2))
    for kind, name in _BLOCKS.items():
        if kind not in blocks:
            raise DataFormatError(p, None, f"missing the '{kind}' block ({name})")
    return BaileyMap(landmarks=blocks["lm"], waypoints=blocks["wp"])
