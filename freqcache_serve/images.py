"""Images from a request: bytes decoded with a fixed set of decoders, sized before they are
decoded, one clear error for anything else. Nothing in a request is used as a path or fetched:
an image is the request's own bytes (a base64 data URL, or a multipart file)."""

from __future__ import annotations

import base64
import binascii
import io
import re

import numpy as np
from PIL import Image

from freqcache_serve.errors import ApiError, bad_request

FORMATS = ("JPEG", "PNG", "WEBP", "BMP")  # the decoders PIL may try; no others are reachable
COLOUR_MODES = ("RGB", "RGBA", "L", "P")  # converted to RGB
DEPTH_MODES = ("I;16", "I;16B", "I", "L")  # InternNav's client sends 16-bit PNG depth
DATA_URL = re.compile(r"data:image/(?P<kind>[a-z0-9.+-]+);base64,(?P<data>.*)", re.DOTALL)


def from_data_url(url: object, param: str, max_pixels: int) -> Image.Image:
    """An RGB image from ``data:image/...;base64,...``; a remote URL is refused (never fetched)."""
    if not isinstance(url, str):
        raise bad_request("invalid_image_url", f"{param} must be a string", param)
    match = DATA_URL.fullmatch(url.strip())
    if match is None:
        shown = url[:40] + ("..." if len(url) > 40 else "")
        raise bad_request(
            "invalid_image_url",
            f"{param} must be a base64 data URL (data:image/png;base64,...); got {shown!r}: the server fetches nothing",
            param,
        )
    try:
        data = base64.b64decode(match["data"], validate=True)
    except (binascii.Error, ValueError) as error:
        raise bad_request(
            "invalid_base64", f"{param}: the data URL's base64 does not decode ({error})", param
        ) from None
    return colour_image(data, param, max_pixels)


def colour_image(data: bytes, param: str, max_pixels: int) -> Image.Image:
    """``data`` decoded to an RGB image."""
    image = in_mode(opened(data, param, max_pixels), COLOUR_MODES, param, "images")
    return image.convert("RGB")


def depth_image(data: bytes, param: str, max_pixels: int) -> np.ndarray:
    """``data`` decoded to a depth map in metres, as InternNav's server reads it (value / 10000)."""
    image = in_mode(opened(data, param, max_pixels), DEPTH_MODES, param, "depth images")
    return np.asarray(image.convert("I"), dtype=np.float32) / 10000.0


def in_mode(image: Image.Image, modes: tuple[str, ...], param: str, what: str) -> Image.Image:
    """``image`` if its mode is one of ``modes``."""
    if image.mode not in modes:
        raise bad_request(
            "unsupported_image_mode",
            f"{param}: {what} in mode {image.mode} are not supported ({', '.join(modes)})",
            param,
        )
    return image


def opened(data: bytes, param: str, max_pixels: int) -> Image.Image:
    """``data`` opened and fully decoded: a known format, one frame, at most ``max_pixels`` pixels
    (checked from the header, before the pixels are decoded)."""
    if not data:
        raise bad_request("empty_image", f"{param}: the image is empty (0 bytes)", param)
    try:
        image = Image.open(io.BytesIO(data), formats=FORMATS)
        width, height = image.size  # from the header: a bomb is refused before it is decoded
        if width * height > max_pixels:
            raise ApiError(
                413,
                "image_too_large",
                f"{param}: {width}x{height} is {width * height} pixels, above the server's {max_pixels}",
                param,
            )
        if width == 0 or height == 0:
            raise bad_request("empty_image", f"{param}: the image is {width}x{height}", param)
        if getattr(image, "n_frames", 1) > 1:
            raise bad_request("animated_image", f"{param}: animated images are not supported", param)
        image.load()
    except ApiError:
        raise
    except Image.DecompressionBombError:  # PIL's own bound, should the server's be set above it
        raise ApiError(413, "image_too_large", f"{param}: the image is too large to decode", param) from None
    except (OSError, SyntaxError, ValueError, EOFError) as error:  # PIL's ways of saying "not this"
        reason = "truncated or damaged" if isinstance(error, OSError | EOFError) and "truncated" in str(error) else None
        known = ", ".join(FORMATS)
        message = f"{param}: {reason}" if reason else f"{param}: not an image the server reads ({known})"
        raise bad_request("invalid_image", message, param) from None
    return image
