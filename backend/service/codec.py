"""Images and depth maps to and from the wire: base64 PNG for RGB, base64 float32 or
16-bit PNG in millimetres for depth (docs/api.md). Every decode checks what it got and
raises `CodecError` with a message that names the field."""

from __future__ import annotations

import base64
import binascii
import io
import struct
import zlib

import numpy as np
from PIL import Image, UnidentifiedImageError

from sim.cameras import CameraFrame
from sim.observation import Observation

DEPTH_ENCODINGS = ("float32", "png16_mm")


class CodecError(ValueError):
    pass


def _b64decode(data: str, field: str) -> bytes:
    try:
        return base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise CodecError(f"{field} is not valid base64: {exc}") from None


def png_bytes(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", compress_level=3)
    return buffer.getvalue()


def encode_rgb(rgb: np.ndarray) -> str:
    return base64.b64encode(png_bytes(rgb)).decode()


def encode_depth(depth: np.ndarray, encoding: str = "float32") -> dict:
    if encoding == "float32":
        data = np.ascontiguousarray(depth, dtype="<f4").tobytes()
    elif encoding == "png16_mm":
        data = png_bytes(np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16))
    else:
        raise CodecError(f"unknown depth encoding {encoding!r}; choose from {DEPTH_ENCODINGS}")
    return {"encoding": encoding, "data": base64.b64encode(data).decode()}


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG colour types -> samples per pixel (gray, RGB, palette index, gray + alpha, RGBA)
PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}


def png_header(data: bytes, field: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR, checked: a PNG, not interlaced."""
    if not data.startswith(PNG_SIGNATURE) or len(data) < 33 or data[12:16] != b"IHDR":
        raise CodecError(f"{field} must be a PNG image (its first bytes are not a PNG header)")
    width, height = struct.unpack(">II", data[16:24])
    depth, colour, interlace = data[24], data[25], data[28]
    if colour not in PNG_SAMPLES or width == 0 or height == 0:
        raise CodecError(f"{field} has a malformed PNG header")
    if interlace:
        raise CodecError(f"{field} is an interlaced PNG: send a plain (non-interlaced) one")
    return width, height, depth, colour


def _complete(data: bytes, field: str, width: int, height: int, depth: int, colour: int) -> None:
    """Refuse a PNG whose image data holds fewer rows than its header declares (a decoder would
    fill them in black): the IDAT chunks, inflated, must be one filter byte and the samples of
    every row."""
    chunks, offset = [], 8
    while offset + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[offset : offset + 8])
        if kind == b"IDAT":
            chunks.append(data[offset + 8 : offset + 8 + length])
        offset += 12 + length
        if kind == b"IEND":
            break
    row = 1 + (width * PNG_SAMPLES[colour] * depth + 7) // 8
    inflator = zlib.decompressobj()
    try:
        got = len(inflator.decompress(b"".join(chunks), row * height + 1))
    except zlib.error:
        raise CodecError(f"{field} has corrupt PNG image data") from None
    if got < row * height:
        raise CodecError(
            f"{field} holds image data for {got // row} of the {height} rows its header declares"
        )


def _open_png(data: bytes, field: str, shape: tuple[int, int] | None) -> Image.Image:
    """The PNG, decoded only once its header's size is `shape` (rows, columns) and its data is
    complete: a 20000 x 20000 image is refused from its first bytes, never decompressed."""
    width, height, depth, colour = png_header(data, field)
    if shape is not None and (height, width) != tuple(shape):
        raise CodecError(f"{field} is {height} x {width}; this model takes {shape[0]} x {shape[1]} images")
    _complete(data, field, width, height, depth, colour)
    try:
        image = Image.open(io.BytesIO(data))
        image.load()
        return image
    except (UnidentifiedImageError, OSError, SyntaxError, Image.DecompressionBombError) as exc:
        raise CodecError(f"{field} is not a readable PNG image ({type(exc).__name__})") from None


def decode_rgb(data: str, field: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    image = _open_png(_b64decode(data, field), field, shape)
    if image.mode not in ("RGB", "RGBA"):
        raise CodecError(f"{field} must be an RGB PNG, got mode {image.mode}")
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def decode_depth(depth: dict, shape: tuple[int, int], field: str) -> np.ndarray:
    encoding, raw = depth.get("encoding"), _b64decode(depth.get("data", ""), f"{field}.data")
    if encoding == "float32":
        expected = shape[0] * shape[1] * 4
        if len(raw) != expected:
            raise CodecError(
                f"{field} has {len(raw)} bytes; a {shape[0]} x {shape[1]} float32 depth map has {expected}"
            )
        values = np.frombuffer(raw, dtype="<f4").reshape(shape).astype(np.float32)
    elif encoding == "png16_mm":
        if png_header(raw, field)[2:] != (16, 0):
            raise CodecError(f"{field} must be a 16-bit single-channel (grayscale) PNG of millimetres")
        values = np.asarray(_open_png(raw, field, shape), dtype=np.float32) / 1000.0
    else:
        raise CodecError(f"{field}.encoding must be one of {DEPTH_ENCODINGS}, got {encoding!r}")
    if not np.all(np.isfinite(values)):
        raise CodecError(f"{field} has non-finite values (NaN or infinity)")
    return values


def decode_observation(payload: dict, image_size: int | None = None) -> Observation:
    """The API's observation JSON (already schema-checked for types) -> an Observation. With
    `image_size`, every image must be that square, checked from its header before it is decoded,
    so a request costs at most four such images of memory whatever it claims."""
    cameras = {}
    shape = None if image_size is None else (image_size, image_size)
    for name, camera in payload["cameras"].items():
        rgb = decode_rgb(camera["rgb_png"], f"observation.cameras.{name}.rgb_png", shape)
        depth = decode_depth(camera["depth"], rgb.shape[:2], f"observation.cameras.{name}.depth")
        cameras[name] = CameraFrame(
            rgb=rgb,
            depth=depth,
            intrinsics=np.asarray(camera["intrinsics"], dtype=np.float64),
            extrinsics=np.asarray(camera["extrinsics"], dtype=np.float64),
        )
    return Observation(
        cameras=cameras,
        gripper_pose=np.asarray(payload["gripper_pose"], dtype=np.float64),
        gripper_open=float(payload["gripper_open"]),
        finger_positions=np.asarray(payload["finger_positions"], dtype=np.float64),
        timestep=int(payload["timestep"]),
    )


def encode_observation(observation: Observation, depth_encoding: str = "float32") -> dict:
    """An Observation -> the API's JSON (what a client of `/predict` sends)."""
    return {
        "cameras": {
            name: {
                "rgb_png": encode_rgb(frame.rgb),
                "depth": encode_depth(frame.depth, depth_encoding),
                "intrinsics": np.asarray(frame.intrinsics).tolist(),
                "extrinsics": np.asarray(frame.extrinsics).tolist(),
            }
            for name, frame in observation.cameras.items()
        },
        "gripper_pose": np.asarray(observation.gripper_pose).tolist(),
        "gripper_open": float(observation.gripper_open),
        "finger_positions": np.asarray(observation.finger_positions).tolist(),
        "timestep": int(observation.timestep),
    }
