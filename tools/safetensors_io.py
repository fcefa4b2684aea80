"""A small numpy-only reader/writer for the safetensors format.

Layout (https://huggingface.co/docs/safetensors): an 8-byte little-endian
unsigned header length, a UTF-8 JSON header mapping each tensor name to
{"dtype", "shape", "data_offsets": [begin, end]} (offsets relative to the end
of the header) plus an optional "__metadata__" of string pairs, then the raw
little-endian data. Kept free of pip packages so that the tools run with the
distribution's Python alone; graph/safetensors.cpp is the C++ twin.
"""

import json
import os
import struct

import numpy as np

_DTYPES = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_NAMES = {v: k for k, v in _DTYPES.items()}

# A header larger than this is certainly not a checkpoint header; refusing it
# early turns a wrong file into a clear error instead of a huge allocation.
_MAX_HEADER = 100 * 1024 * 1024


class SafetensorsError(ValueError):
    pass


def _bf16_to_f32(raw):
    u16 = np.frombuffer(raw, dtype="<u2").astype(np.uint32)
    return (u16 << 16).view(np.float32)


def read(path):
    """Returns (tensors: dict name -> np.ndarray, metadata: dict str -> str).

    BF16 tensors are widened to float32 (numpy has no bfloat16)."""
    with open(path, "rb") as f:
        blob = f.read()
    if len(blob) < 8:
        raise SafetensorsError(f"{path}: too short for a safetensors file ({len(blob)} bytes)")
    (n,) = struct.unpack("<Q", blob[:8])
    if n > _MAX_HEADER or 8 + n > len(blob):
        raise SafetensorsError(f"{path}: header length {n} does not fit the file of {len(blob)} bytes")
    try:
        header = json.loads(blob[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SafetensorsError(f"{path}: the header is not valid JSON: {e}") from None
    if not isinstance(header, dict):
        raise SafetensorsError(f"{path}: the header must be a JSON object")
    data = memoryview(blob)[8 + n :]
    metadata = header.pop("__metadata__", {}) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise SafetensorsError(f"{path}: __metadata__ must map strings to strings")
    out = {}
    for name, info in header.items():
        try:
            dtype, shape, (begin, end) = info["dtype"], [int(s) for s in info["shape"]], info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise SafetensorsError(f"{path}: tensor '{name}' needs dtype, shape and data_offsets") from None
        if dtype != "BF16" and dtype not in _DTYPES:
            raise SafetensorsError(f"{path}: tensor '{name}' has unsupported dtype {dtype}")
        itemsize = 2 if dtype == "BF16" else _DTYPES[dtype].itemsize
        count = int(np.prod(shape, dtype=np.int64))
        if any(s < 0 for s in shape) or not (0 <= begin <= end <= len(data)) or end - begin != count * itemsize:
            raise SafetensorsError(
                f"{path}: tensor '{name}' of shape {shape} and dtype {dtype} has a byte range "
                f"[{begin}, {end}) that does not fit ({count * itemsize} bytes needed, {len(data)} available)"
            )
        raw = data[begin:end]
        arr = _bf16_to_f32(raw) if dtype == "BF16" else np.frombuffer(raw, dtype=_DTYPES[dtype])
        out[name] = arr.reshape(shape).copy()
    return out, dict(metadata)


def write(path, tensors, metadata=None):
    """Writes name -> array (numpy arrays or anything np.asarray accepts).

    Names are stored in sorted order; the header is padded with spaces to a
    multiple of 8 bytes so the data is aligned. The file is written to a
    temporary name and renamed into place, so a failed write never leaves a
    truncated checkpoint behind."""
    header = {}
    chunks = []
    offset = 0
    for name in sorted(tensors):
        arr = np.ascontiguousarray(np.asarray(tensors[name]))
        dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if dt not in _NAMES:
            raise SafetensorsError(f"tensor '{name}': cannot store numpy dtype {arr.dtype}")
        raw = arr.astype(dt, copy=False).tobytes()
        header[name] = {"dtype": _NAMES[dt], "shape": list(arr.shape), "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(text)))
            f.write(text)
            for c in chunks:
                f.write(c)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
