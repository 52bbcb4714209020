"""Map files: a probability PNG and ROS ``map_server`` PGM (P5) + YAML, with a reader.

NumPy only, never traced. Images are written top row first (the row of largest ``y``), so the
grid's row ``rows - 1`` is the image's first line, as ``map_server`` expects: its ``origin`` is
the world pose of the lower-left pixel.
"""

from __future__ import annotations

import math
import os
import pathlib
from dataclasses import dataclass

import numpy as np

from ..io import DataFormatError
from ._spec import GridSpec

# ROS map_saver's trinary values: occupied, free, unknown.
PGM_OCCUPIED = 0
PGM_FREE = 254
PGM_UNKNOWN = 205


def _grid_np(grid_logodds, name: str = "grid_logodds") -> np.ndarray:
    g = np.asarray(grid_logodds, dtype=np.float64)
    if g.ndim != 2 or min(g.shape) < 1:
        raise ValueError(f"{name} must be a non-empty 2D (rows, cols) array, got shape {g.shape}")
    if np.any(np.isnan(g)):
        r, c = (int(i) for i in np.argwhere(np.isnan(g))[0])
        raise ValueError(f"{name} must not hold NaN, got NaN at [{r}, {c}]")
    return g


def _probability(g: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(g, -500.0, 500.0)))


def write_png(path: str | os.PathLike[str], grid_logodds) -> pathlib.Path:
    """Write the occupancy probability as an 8-bit grey PNG, one pixel per cell.

    Pixel value ``round(255 (1 - p))``, ``p = 1 / (1 + exp(-l))``: occupied black, free white,
    unknown (``l = 0``) 128; top row = largest ``y``. Creates the parent directory.
    """
    from PIL import Image

    g = _grid_np(grid_logodds)
    img = np.rint(255.0 * (1.0 - _probability(g))).astype(np.uint8)[::-1]
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path)
    return path


def _fmt(x: float) -> str:
    return repr(float(x))


def write_map_server(
    pgm_path: str | os.PathLike[str],
    grid_logodds,
    spec: GridSpec,
    *,
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> tuple[pathlib.Path, pathlib.Path]:
    """Write a ROS ``map_server`` map: ``NAME.pgm`` (binary P5) and ``NAME.yaml`` beside it.

    Trinary image as ``map_saver`` writes it: ``0`` where ``p > occupied_thresh``, ``254`` where
    ``p < free_thresh``, ``205`` (unknown) otherwise, ``p = 1 / (1 + exp(-l))``; top row first.
    The YAML holds ``image`` (the PGM's file name, relative), ``resolution``, ``origin: [x, y,
    0.0]`` (lower-left corner of the map), ``negate: 0``, ``occupied_thresh`` and ``free_thresh``,
    so ``map_server`` reads the value ``v`` back as occupied when ``(255 - v) / 255 >
    occupied_thresh`` and free when it is ``< free_thresh`` (205 gives 0.19608: unknown).

    Returns ``(pgm_path, yaml_path)``. Creates the parent directory.
    """
    g = _grid_np(grid_logodds)
    if g.shape != spec.shape:
        raise ValueError(f"grid_logodds must have the spec's shape {spec.shape}, got {g.shape}")
    if not 0 < free_thresh < occupied_thresh < 1:
        raise ValueError(
            "need 0 < free_thresh < occupied_thresh < 1, got "
            f"free_thresh={free_thresh}, occupied_thresh={occupied_thresh}"
        )
    p = _probability(g)
    img = np.full(g.shape, PGM_UNKNOWN, np.uint8)
    img[p > occupied_thresh] = PGM_OCCUPIED
    img[p < free_thresh] = PGM_FREE
    img = img[::-1]
    pgm_path = pathlib.Path(pgm_path)
    if pgm_path.suffix != ".pgm":
        raise ValueError(f"pgm_path must end in .pgm, got {os.fspath(pgm_path)!r}")
    pgm_path.parent.mkdir(parents=True, exist_ok=True)
    h, w = img.shape
    with open(pgm_path, "wb") as f:
        f.write(f"P5\n# jaxslam occupancy grid\n{w} {h}\n255\n".encode("ascii"))
        f.write(img.tobytes())
    origin = np.asarray(spec.origin, dtype=np.float64)
    yaml_path = pgm_path.with_suffix(".yaml")
    yaml_path.write_text(
        f"image: {pgm_path.name}\n"
        f"resolution: {_fmt(spec.resolution)}\n"
        f"origin: [{_fmt(origin[0])}, {_fmt(origin[1])}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {_fmt(occupied_thresh)}\n"
        f"free_thresh: {_fmt(free_thresh)}\n"
    )
    return pgm_path, yaml_path


@dataclass(frozen=True, eq=False)
class MapServerMap:
    """A map read by :func:`read_map_server`.

    Attributes:
        occupancy: ``(rows, cols)`` int8 in the grid's row-up layout (``occupancy[0]`` is the
            bottom row): ``100`` occupied, ``0`` free, ``-1`` unknown (ROS ``OccupancyGrid``
            values, classified as ``map_server``'s trinary mode does).
        image: ``(rows, cols)`` uint8 pixel values as stored (top row first).
        resolution: metres per cell.
        origin: ``(3,)`` ``[x, y, yaw]`` of the lower-left pixel.
        negate, occupied_thresh, free_thresh: as in the YAML.
    """

    occupancy: np.ndarray
    image: np.ndarray
    resolution: float
    origin: np.ndarray
    negate: int
    occupied_thresh: float
    free_thresh: float

    def spec(self) -> GridSpec:
        """The :class:`GridSpec` of the map (the origin's yaw must be 0)."""
        if self.origin[2] != 0:
            raise ValueError(f"a GridSpec needs an origin yaw of 0, got {self.origin[2]}")
        return GridSpec(
            origin=self.origin[:2], resolution=self.resolution, shape=self.occupancy.shape
        )


def _read_yaml(path: pathlib.Path) -> dict[str, tuple[str, int]]:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataFormatError(path, None, f"not UTF-8 text ({e.reason})") from None
    out: dict[str, tuple[str, int]] = {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        if ":" not in line:
            raise DataFormatError(path, n, f"expected 'key: value', got {raw.strip()!r}")
        key, value = (s.strip() for s in line.split(":", 1))
        if key in out:
            raise DataFormatError(path, n, f"duplicate key {key!r}")
        out[key] = (value.strip("'\""), n)
    return out


def _number(path, key, entry, *, lo=-math.inf, hi=math.inf) -> float:
    value, n = entry
    try:
        x = float(value)
    except ValueError:
        raise DataFormatError(path, n, f"{key} must be a number, got {value!r}") from None
    if not (math.isfinite(x) and lo <= x <= hi):
        raise DataFormatError(path, n, f"{key} must be a finite number in [{lo}, {hi}], got {x}")
    return x


def _read_pgm(path: pathlib.Path) -> np.ndarray:
    data = path.read_bytes()
    tokens: list[bytes] = []
    i = 0
    while len(tokens) < 4:
        while i < len(data) and data[i : i + 1].isspace():
            i += 1
        if i < len(data) and data[i : i + 1] == b"#":
            while i < len(data) and data[i : i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        j = i
        while j < len(data) and not data[j : j + 1].isspace() and data[j : j + 1] != b"#":
            j += 1
        if j == i:
            raise DataFormatError(
                path, None, "truncated PGM header (expected P5 WIDTH HEIGHT MAXVAL)"
            )
        tokens.append(data[i:j])
        i = j
    line = data[:i].count(b"\n") + 1
    if tokens[0] != b"P5":
        raise DataFormatError(path, 1, f"expected a binary PGM ('P5'), got {tokens[0][:8]!r}")
    try:
        w, h, maxval = (int(t) for t in tokens[1:])
    except ValueError:
        raise DataFormatError(
            path, line, f"expected integer WIDTH HEIGHT MAXVAL, got {tokens[1:]}"
        ) from None
    if w < 1 or h < 1 or not 0 < maxval < 256:
        raise DataFormatError(
            path, line, f"expected WIDTH, HEIGHT >= 1 and 0 < MAXVAL < 256, got {w} {h} {maxval}"
        )
    i += 1  # the single whitespace byte after MAXVAL
    pixels = data[i:]
    if len(pixels) != w * h:
        raise DataFormatError(
            path, line, f"expected {w * h} pixel bytes ({w} x {h}), got {len(pixels)}"
        )
    img = np.frombuffer(pixels, np.uint8).reshape(h, w)
    if maxval != 255:
        img = np.rint(img.astype(np.float64) * (255.0 / maxval)).astype(np.uint8)
    return img


def read_map_server(yaml_path: str | os.PathLike[str]) -> MapServerMap:
    """Read a ROS ``map_server`` map (YAML + binary P5 PGM), e.g. from :func:`write_map_server`.

    The YAML is read as flat ``key: value`` lines (``#`` comments); keys ``image``,
    ``resolution``, ``origin`` (``[x, y, yaw]``), ``occupied_thresh``, ``free_thresh`` are
    required, ``negate`` defaults to 0, and ``mode`` (if present) must be ``trinary``. A relative
    ``image`` is relative to the YAML's folder. Pixel ``v`` has ``p = (255 - v) / 255``
    (``v / 255`` with ``negate: 1``) and is occupied (100) when ``p > occupied_thresh``, free (0)
    when ``p < free_thresh``, else unknown (-1). Raises :class:`jaxslam.io.DataFormatError`
    (``FILE:LINE: ...``) on bad content.
    """
    yaml_path = pathlib.Path(yaml_path)
    kv = _read_yaml(yaml_path)
    for key in ("image", "resolution", "origin", "occupied_thresh", "free_thresh"):
        if key not in kv:
            raise DataFormatError(yaml_path, None, f"missing required key {key!r}")
    if "mode" in kv and kv["mode"][0] != "trinary":
        raise DataFormatError(
            yaml_path, kv["mode"][1], f"only mode 'trinary' is supported, got {kv['mode'][0]!r}"
        )
    resolution = _number(yaml_path, "resolution", kv["resolution"], lo=0.0)
    if resolution <= 0:
        raise DataFormatError(
            yaml_path, kv["resolution"][1], f"resolution must be > 0, got {resolution}"
        )
    occ_t = _number(yaml_path, "occupied_thresh", kv["occupied_thresh"], lo=0.0, hi=1.0)
    free_t = _number(yaml_path, "free_thresh", kv["free_thresh"], lo=0.0, hi=1.0)
    negate = 0
    if "negate" in kv:
        value, n = kv["negate"]
        if value not in ("0", "1"):
            raise DataFormatError(yaml_path, n, f"negate must be 0 or 1, got {value!r}")
        negate = int(value)
    value, n = kv["origin"]
    if not (value.startswith("[") and value.endswith("]")):
        raise DataFormatError(yaml_path, n, f"origin must be [x, y, yaw], got {value!r}")
    parts = [s.strip() for s in value[1:-1].split(",")]
    if len(parts) != 3:
        raise DataFormatError(
            yaml_path, n, f"origin must have 3 numbers [x, y, yaw], got {value!r}"
        )
    origin = np.array([_number(yaml_path, "origin", (s, n)) for s in parts])
    image_name, n = kv["image"]
    if not image_name:
        raise DataFormatError(yaml_path, n, "image must name the PGM file")
    img_path = pathlib.Path(image_name)
    if not img_path.is_absolute():
        img_path = yaml_path.parent / img_path
    if not img_path.is_file():
        raise DataFormatError(yaml_path, n, f"image file {os.fspath(img_path)!r} does not exist")
    img = _read_pgm(img_path)
    p = img.astype(np.float64) / 255.0 if negate else (255.0 - img.astype(np.float64)) / 255.0
    occ = np.full(img.shape, -1, np.int8)
    occ[p > occ_t] = 100
    occ[p < free_t] = 0
    return MapServerMap(
        occupancy=occ[::-1].copy(),
        image=img,
        resolution=resolution,
        origin=origin,
        negate=negate,
        occupied_thresh=occ_t,
        free_thresh=free_t,
    )
