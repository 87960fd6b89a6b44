"""Minimal PNG writer/reader for the scan pipeline (docs/scans.md §6.2).

The generator writes its binarised image as a 1-bit grey PNG with a ``pHYs`` chunk (pixel size)
and a ``tEXt`` chunk (keyword ``taichi_bone``, JSON with seed, preset, generator version, pixel
size and frame). Writing the file with zlib + struct ourselves keeps the bytes reproducible (no
encoder options of an imaging library in between). Reading pixels is left to imageio; this module
only reads the metadata chunks back.
"""
from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TEXT_KEY = "taichi_bone"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_png_1bit(path, bone: np.ndarray, pixel_um: float, text: dict | None = None) -> Path:
    """Write a bool image as a 1-bit grey PNG (True = white = bone).

    Args:
        path: output file.
        bone: (rows, cols) bool.
        pixel_um: pixel size (µm), stored in pHYs as pixels per metre (rounded) and exactly in the text.
        text: JSON-serialisable metadata stored under the ``taichi_bone`` tEXt keyword.
    """
    b = np.ascontiguousarray(np.asarray(bone, dtype=bool))
    rows, cols = b.shape
    packed = np.packbits(b, axis=1)  # MSB first, rows padded to whole bytes: the PNG 1-bit layout
    raw = np.concatenate([np.zeros((rows, 1), np.uint8), packed], axis=1).tobytes()  # filter 0 per row
    ppm = int(round(1e6 / float(pixel_um)))
    out = [PNG_SIGNATURE,
           _chunk(b"IHDR", struct.pack(">IIBBBBB", cols, rows, 1, 0, 0, 0, 0)),
           _chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1))]
    if text is not None:
        payload = json.dumps(text, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
        out.append(_chunk(b"tEXt", TEXT_KEY.encode("latin-1") + b"\x00" + payload.encode("latin-1")))
    out += [_chunk(b"IDAT", zlib.compress(raw, 9)), _chunk(b"IEND", b"")]
    path = Path(path)
    path.write_bytes(b"".join(out))
    return path


def read_png_metadata(path) -> dict:
    """Metadata chunks of a PNG: ``{'pixel_um': float|None, 'text': dict}`` (empty if not a PNG).

    ``pixel_um`` comes from the ``taichi_bone`` text (exact) if present, else from pHYs when its unit
    is the metre.
    """
    data = Path(path).read_bytes()
    if not data.startswith(PNG_SIGNATURE):
        return {"pixel_um": None, "text": {}}
    pos, phys_um, texts = len(PNG_SIGNATURE), None, {}
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"pHYs" and length == 9:
            px, py, unit = struct.unpack(">IIB", body)
            if unit == 1 and px > 0 and px == py:
                phys_um = 1e6 / px
        elif kind == b"tEXt" and b"\x00" in body:
            key, val = body.split(b"\x00", 1)
            texts[key.decode("latin-1")] = val.decode("latin-1")
        elif kind == b"zTXt" and b"\x00" in body:
            key, rest = body.split(b"\x00", 1)
            try:
                texts[key.decode("latin-1")] = zlib.decompress(rest[1:]).decode("latin-1")
            except zlib.error:
                pass
        elif kind == b"IEND":
            break
    meta = {}
    if TEXT_KEY in texts:
        try:
            meta = json.loads(texts[TEXT_KEY])
        except json.JSONDecodeError:
            meta = {}
    pixel_um = meta.get("pixel_um", phys_um) if isinstance(meta, dict) else phys_um
    return {"pixel_um": None if pixel_um is None else float(pixel_um), "text": meta}
