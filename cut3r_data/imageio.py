"""Image encoding and decoding: the one place OpenCV is imported, so its environment is set first.

OpenEXR reading in OpenCV is off unless ``OPENCV_IO_ENABLE_OPENEXR`` is set *before* ``import cv2``,
and the 5.x ``opencv-python-headless`` wheels are built without OpenEXR at all, which is why the
project pins ``opencv-python-headless<5`` (several raw datasets ship EXR depth; the check is
``tests/test_schema.py::test_exr_roundtrip``). Every module uses the helpers here instead of cv2
directly for images, so the channel-order convention (RGB in, RGB out) lives in one place.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["cv2", "limit_threads", "encode_jpeg", "encode_png", "decode_rgb", "decode_gray", "ImageDecodeError"]



def limit_threads(n: int = 1) -> None:
    """Cap OpenCV's own thread pool at ``n`` threads for this process.

    Called where a process starts its work (the preprocessing runner, each loader worker, the
    benchmarks), never on import: the many worker processes of a run would otherwise each start a
    pool as large as the machine and oversubscribe the cores, but a user's own program that merely
    imports the library keeps its settings.
    """
    cv2.setNumThreads(int(n))


class ImageDecodeError(ValueError):
    """Bytes that are not a decodable image."""


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (4:2:0, baseline; deterministic for a given libjpeg)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ImageDecodeError("JPEG encoding failed")
    return buf.tobytes()


def encode_png(img: np.ndarray, level: int = 3) -> bytes:
    """uint8/uint16 (H, W) or (H, W, 3) RGB array -> PNG bytes."""
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise ImageDecodeError("PNG encoding failed")
    return buf.tobytes()


_REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_rgb(data: bytes, reduce: int = 1) -> np.ndarray:
    """Encoded image bytes -> (H, W, 3) uint8 RGB. Raises ImageDecodeError.

    ``reduce`` = 2, 4 or 8 decodes a JPEG at 1/reduce of its size with libjpeg's DCT scaling
    (``(ceil(H / r), ceil(W / r))``; reduced pixel ``i`` covers full pixels ``[r i, r i + r)``), at
    ~1/3 of the full decode's cost for r = 2; other formats are decoded and then area-reduced.
    """
    buf = np.frombuffer(data, np.uint8)
    if reduce == 1:
        # The decoder writes RGB itself (OpenCV >= 4.10), saving the BGR -> RGB pass (bit-identical).
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB)
        if img is None:
            raise ImageDecodeError(f"{len(data)} bytes do not decode as an image")
        return img
    if reduce not in _REDUCED:
        raise ValueError(f"reduce must be 1, 2, 4 or 8, got {reduce}")
    img = cv2.imdecode(buf, _REDUCED[reduce])  # (OpenCV cannot combine REDUCED with COLOR_RGB)
    if img is None:
        raise ImageDecodeError(f"{len(data)} bytes do not decode as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_gray(data: bytes) -> np.ndarray:
    """Encoded single-channel image bytes -> (H, W) array of its stored dtype."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageDecodeError(f"{len(data)} bytes do not decode as an image")
    if img.ndim == 3:
        img = img[..., 0]
    return img
