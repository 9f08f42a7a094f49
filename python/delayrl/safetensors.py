"""A reader of safetensors files (``F32`` and ``F64`` tensors), numpy only.

The format: an 8-byte little-endian unsigned header length ``N``; ``N`` bytes of a
UTF-8 JSON object mapping each tensor's name to ``{"dtype", "shape",
"data_offsets": [begin, end]}`` (offsets into the data that follows, which the tensors
cover exactly, without gaps or overlaps), plus an optional ``"__metadata__"`` object of
strings; then the raw little-endian, row-major data. Everything is checked before a
tensor is returned; a file that breaks a rule raises :class:`~delayrl.DelayrlError`
naming the file and the rule.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DelayrlError

#: The element types this reader takes, by their safetensors names.
DTYPES: dict[str, np.dtype[Any]] = {"F32": np.dtype("<f4"), "F64": np.dtype("<f8")}
#: The safetensors names of the types the format knows but this reader refuses.
OTHER_DTYPES = ("BOOL", "U8", "I8", "I16", "U16", "F16", "BF16", "I32", "U32", "I64", "U64")
# The header is JSON text; the reference implementation refuses more than 100 MB.
MAX_HEADER_BYTES = 100_000_000


def load_file(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The tensors of a safetensors file by name (read-only arrays)."""
    tensors, _ = load_file_with_metadata(path)
    return tensors


def load_file_with_metadata(
    path: str | os.PathLike[str],
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The tensors of a safetensors file by name, and its ``__metadata__``."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise DelayrlError(f"{os.fspath(path)}: cannot read: {e.strerror}") from None
    return parse(data, os.fspath(path))


def parse(data: bytes, name: str = "safetensors") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Parses a whole safetensors file held in ``data``; ``name`` is used in errors."""

    def bad(problem: str) -> DelayrlError:
        return DelayrlError(f"{name}: not a valid safetensors file: {problem}")

    if len(data) < 8:
        raise bad(f"{len(data)} bytes, fewer than the 8 of the header length")
    n = int.from_bytes(data[:8], "little")
    if n > MAX_HEADER_BYTES:
        raise bad(f"a header of {n} bytes (at most {MAX_HEADER_BYTES})")
    if 8 + n > len(data):
        raise bad(f"a header of {n} bytes in a file of {len(data)}")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"), object_pairs_hook=_unique_keys)
    except _DuplicateKey as e:
        raise bad(f"the header names {e.args[0]!r} twice") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise bad(f"the header is not UTF-8 JSON ({e})") from None
    if not isinstance(header, dict):
        raise bad("the header is not a JSON object")
    buffer = memoryview(data)[8 + n :]
    metadata = header.pop("__metadata__", {})
    if not isinstance(metadata, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
    ):
        raise bad("__metadata__ is not an object of strings")
    spans: list[tuple[int, int, str]] = []
    tensors: dict[str, np.ndarray] = {}
    for key, info in header.items():
        where = f"tensor {key!r}"
        if not isinstance(info, dict) or set(info) != {"dtype", "shape", "data_offsets"}:
            raise bad(f"{where}: expected exactly dtype, shape and data_offsets")
        dtype_name, shape, offsets = info["dtype"], info["shape"], info["data_offsets"]
        if dtype_name in OTHER_DTYPES:
            raise bad(f"{where}: dtype {dtype_name} is not supported (F32 and F64 are)")
        if dtype_name not in DTYPES:
            raise bad(f"{where}: unknown dtype {dtype_name!r}")
        if not isinstance(shape, list) or not all(_is_count(d) for d in shape):
            raise bad(f"{where}: shape {shape!r} is not a list of sizes ≥ 0")
        if (
            not isinstance(offsets, list)
            or len(offsets) != 2
            or not all(_is_count(o) for o in offsets)
            or offsets[0] > offsets[1]
        ):
            raise bad(f"{where}: data_offsets {offsets!r} is not [begin, end] with begin ≤ end")
        begin, end = offsets
        dtype = DTYPES[dtype_name]
        want = dtype.itemsize * math.prod(shape)
        if end - begin != want:
            raise bad(f"{where}: {end - begin} bytes for {dtype_name} {shape} (needs {want})")
        if end > len(buffer):
            raise bad(f"{where}: data_offsets {offsets} beyond the {len(buffer)} bytes of data")
        spans.append((begin, end, key))
        tensors[key] = np.frombuffer(buffer[begin:end], dtype=dtype).reshape(shape)
    at = 0
    for begin, end, key in sorted(spans):
        if begin != at:
            what = (
                "overlaps the tensor before it"
                if begin < at
                else f"leaves bytes {at}..{begin} unused"
            )
            raise bad(f"tensor {key!r}: data_offsets [{begin}, {end}] {what}")
        at = end
    if at != len(buffer):
        raise bad(f"bytes {at}..{len(buffer)} of the data belong to no tensor")
    return tensors, metadata


class _DuplicateKey(Exception):
    """A JSON object with a key twice."""


def _unique_keys(pairs: list[tuple[str, object]]) -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _is_count(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0
