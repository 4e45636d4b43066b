"""Camera images <-> ``ata.v1.Image``: raw RGB8, JPEG and PNG.

Images are numpy arrays ``H x W x 3``, ``uint8``, RGB, top row first (the wire convention).
Encoding takes any such array (non-contiguous views such as ``img[::-1, ::-1]`` included);
decoding returns a fresh, writable, C-contiguous array.
"""

from __future__ import annotations

import io
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from .errors import InvalidArgumentError
from .proto import types_pb2

__all__ = ["Encoding", "check_rgb", "decode_image", "encode_image", "encoded_data", "encoding_number"]

#: How a frame travels: uncompressed RGB8, JPEG (lossy, ~10x smaller) or PNG (lossless).
Encoding = Literal["raw", "jpeg", "png"]

_ENCODINGS: dict[str, Any] = {
    "raw": types_pb2.IMAGE_ENCODING_RAW_RGB8,
    "jpeg": types_pb2.IMAGE_ENCODING_JPEG,
    "png": types_pb2.IMAGE_ENCODING_PNG,
}


def check_rgb(image: npt.ArrayLike, field: str = "image") -> npt.NDArray[np.uint8]:
    """``image`` as a C-contiguous ``H x W x 3`` uint8 array, or :class:`InvalidArgumentError`
    naming ``field``."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise InvalidArgumentError(f"{field}: expected dtype uint8, got {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InvalidArgumentError(f"{field}: expected an H x W x 3 RGB array, got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InvalidArgumentError(f"{field}: empty image {arr.shape[1]}x{arr.shape[0]}")
    return np.ascontiguousarray(arr)


def encoding_number(encoding: str, field: str = "image") -> Any:
    """The ``ata.v1.ImageEncoding`` value of ``"raw"``, ``"jpeg"`` or ``"png"``."""
    number = _ENCODINGS.get(encoding)
    if number is None:
        raise InvalidArgumentError(f"{field}: unknown encoding {encoding!r}: use 'raw', 'jpeg' or 'png'")
    return number


def encoded_data(arr: npt.NDArray[np.uint8], encoding: Encoding, quality: int = 90, field: str = "image") -> bytes:
    """The bytes of a checked RGB array (:func:`check_rgb`) in ``encoding``."""
    if encoding == "raw":
        return arr.tobytes()
    from PIL import Image as PILImage

    buf = io.BytesIO()
    pil = PILImage.fromarray(arr)  # uint8 H x W x 3 is inferred as RGB
    if encoding == "jpeg":
        if not 1 <= quality <= 100:
            raise InvalidArgumentError(f"{field}: JPEG quality must be in 1..100, got {quality}")
        pil.save(buf, format="JPEG", quality=int(quality))
    else:
        pil.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode_image(
    image: npt.ArrayLike,
    encoding: Encoding = "raw",
    *,
    quality: int = 90,
    field: str = "image",
) -> types_pb2.Image:
    """Encode an ``H x W x 3`` uint8 RGB array as an ``ata.v1.Image``.

    ``jpeg`` uses Pillow at ``quality`` (1-95) with 4:2:0 subsampling (Pillow's default);
    ``png`` is lossless.  Width and height are always set.
    """
    arr = check_rgb(image, field)
    h, w = int(arr.shape[0]), int(arr.shape[1])
    number = encoding_number(encoding, field)
    return types_pb2.Image(encoding=number, width=w, height=h, data=encoded_data(arr, encoding, quality, field))


def decode_image(
    image: types_pb2.Image,
    *,
    field: str = "image",
    max_pixels: int | None = None,
) -> npt.NDArray[np.uint8]:
    """Decode an ``ata.v1.Image`` (raw RGB8, JPEG or PNG) to an ``H x W x 3`` uint8 RGB array.

    Follows the rules of ``types.proto``: RAW_RGB8 needs width, height and exactly ``w*h*3``
    bytes; JPEG/PNG are decoded to RGB (gray expanded, alpha dropped, 16-bit PNG rejected) and a
    non-zero width/height must match the file.  Errors are :class:`InvalidArgumentError` whose
    message starts with ``field``.
    """
    enc = int(image.encoding)
    w, h = int(image.width), int(image.height)

    def check_pixels(pw: int, ph: int) -> None:
        if max_pixels is not None and pw * ph > max_pixels:
            raise InvalidArgumentError(
                f"{field}.size: {pw}x{ph} = {pw * ph} pixels exceeds the limit of {max_pixels} pixels"
            )

    if enc == types_pb2.IMAGE_ENCODING_RAW_RGB8:
        if w == 0 or h == 0:
            which = "width" if w == 0 else "height"
            raise InvalidArgumentError(f"{field}.{which}: must be > 0 for RAW_RGB8, got {w}x{h}")
        check_pixels(w, h)
        expected = w * h * 3
        if len(image.data) != expected:
            raise InvalidArgumentError(
                f"{field}.data: expected {expected} bytes for {w}x{h} RAW_RGB8, got {len(image.data)}"
            )
        return np.frombuffer(image.data, dtype=np.uint8).reshape(h, w, 3).copy()
    if enc in (types_pb2.IMAGE_ENCODING_JPEG, types_pb2.IMAGE_ENCODING_PNG):
        from PIL import Image as PILImage
        from PIL import UnidentifiedImageError

        name = "JPEG" if enc == types_pb2.IMAGE_ENCODING_JPEG else "PNG"
        try:
            pil = PILImage.open(io.BytesIO(image.data), formats=[name])
            dw, dh = pil.size
            check_pixels(dw, dh)
            if pil.mode in ("I;16", "I;16B", "I;16L", "I", "F") or "16" in pil.mode:
                raise InvalidArgumentError(f"{field}.data: {pil.mode} {name} is not supported (8-bit only)")
            pil.load()
        except InvalidArgumentError:
            raise
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
            raise InvalidArgumentError(f"{field}.data: not a valid {name}: {e}") from e
        if dw == 0 or dh == 0:
            raise InvalidArgumentError(f"{field}.data: decoded image is empty ({dw}x{dh})")
        if (w != 0 and w != dw) or (h != 0 and h != dh):
            raise InvalidArgumentError(f"{field}.width: declared {w}x{h} but the file is {dw}x{dh}")
        return np.array(pil.convert("RGB"), dtype=np.uint8, copy=True)
    raise InvalidArgumentError(
        f"{field}.encoding: must be IMAGE_ENCODING_RAW_RGB8, IMAGE_ENCODING_JPEG or IMAGE_ENCODING_PNG, got {enc}"
    )
