"""sensor_msgs/CompressedImage <-> numpy for colour, depth and instance masks, as ROS 2 Jazzy image_transport writes.

Formats (the `format` field picks the codec; the bytes are never sniffed):

- colour (compressed_image_transport): "<encoding>; jpeg compressed bgr8" / "<encoding>; png compressed bgr8",
  "mono8; jpeg compressed mono8", or just "jpeg" / "png". The data is a plain JPEG or PNG file in true colour
  order (the plugin converts to bgr8 before cv::imencode), so pillow's RGB is right; grey gives 3 equal channels,
  alpha is dropped.
- depth (compressed_depth_image_transport): "16UC1; compressedDepth png" / "32FC1; compressedDepth png" (older
  writers: "...; compressedDepth"). The data is a 12-byte little-endian ConfigHeader (int32 compressionFormat,
  0 = INV_DEPTH; float32 depthParam A, B) followed by a 16-bit grey PNG: millimetres for 16UC1 (0 invalid,
  header parameters unused), quantised inverse depth v for 32FC1, depth = A / (v - B) and v = 0 invalid. The
  plugin writes v = trunc(A / d + B) in float32 for d < depth_max, with A = q (q + 1) and B = 1 - A / depth_max
  (q = depth_quantization). "compressedDepth rvl" is refused.
- instance masks: PNG only (lossless), e.g. "16UC1; png compressed " (compressed_image_transport names a target
  encoding only for colour sources) or "mono8; png compressed mono8"; an 8- or 16-bit grey PNG of ids. JPEG is
  lossy and refused.

Pure functions (numpy + pillow, no rclpy, no cv2) that read any object with the ROS field names, so they serve
rclpy and rosbags messages alike. The encoders return (format, flat uint8 data) for
compressed_image_message_fields.
"""

from __future__ import annotations

import io
import re
import struct
from typing import Any, Literal

import numpy as np
from PIL import Image, UnidentifiedImageError

from byenc_ros.conversions import (
    DEPTH_ENCODINGS,
    ConversionError,
    MessageFields,
    as_uint8,
    depth_to_millimetres,
    header_fields,
)

# compressed_depth_image_transport ConfigHeader: compressionFormat, depthParam[0] (A), depthParam[1] (B)
CONFIG_HEADER = struct.Struct("<iff")
INV_DEPTH = 0
INSTANCES_FORMAT = "16UC1; png compressed "
COLOUR_MODES = ("L", "LA", "P", "RGB", "RGBA")
GREY_MODES = ("L", "I;16", "I;16B", "I;16L", "I")
MASK_MODES = (*GREY_MODES, "1", "P")
UINT16_LIMIT = 65536


def _codec(image_format: str, what: str) -> str:
    """'jpeg' or 'png': the one of the two that a compressed_image_transport format string names."""
    words = set(re.findall(r"[a-z0-9]+", image_format.lower()))
    if "compresseddepth" in words:
        raise ConversionError(f"{what}: format '{image_format}' is compressedDepth, not compressed")
    codecs = sorted(words & {"jpeg", "png"})
    if len(codecs) != 1:
        raise ConversionError(f"{what}: format '{image_format}' does not name one codec, jpeg or png")
    return codecs[0]


def _open(data: Any, codec: str, what: str) -> Image.Image:
    """Decode a payload with pillow as exactly the given codec."""
    try:
        image = Image.open(io.BytesIO(as_uint8(data).tobytes()), formats=[codec.upper()])
        image.load()
    except UnidentifiedImageError as error:
        raise ConversionError(f"{what}: corrupt {codec} data (not a {codec} file)") from error
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
        raise ConversionError(f"{what}: corrupt {codec} data ({error})") from error
    return image


def _grey_values(image: Image.Image, modes: tuple[str, ...], what: str) -> np.ndarray:
    """The pixel values of a single-channel image (integer dtype, any byte order)."""
    if image.mode not in modes:
        raise ConversionError(f"{what}: png has pixel mode {image.mode}, expected a single-channel one of {modes}")
    return np.asarray(image)


def rgb_from_compressed(msg: Any) -> np.ndarray:
    """Colour CompressedImage (jpeg or png, as its format says) -> (H, W, 3) uint8 RGB."""
    codec = _codec(msg.format, "colour image")
    image = _open(msg.data, codec, "colour image")
    if image.mode not in COLOUR_MODES:
        raise ConversionError(f"colour image: {codec} has pixel mode {image.mode}, expected one of {COLOUR_MODES}")
    return np.array(image.convert("RGB"))


def _depth_encoding(image_format: str) -> str:
    """The source encoding of a compressedDepth format string (no ';' counts as png, as in the plugin); refuses
    every compression but png."""
    encoding, separator, compression = image_format.partition(";")
    if separator and compression.split() not in (["compressedDepth"], ["compressedDepth", "png"]):
        if "rvl" in compression.split():
            raise ConversionError("depth image: compressedDepth rvl is not supported, record png")
        raise ConversionError(f"depth image: format '{image_format}' is not compressedDepth png")
    encoding = encoding.strip()
    if encoding not in DEPTH_ENCODINGS:
        raise ConversionError(f"depth image has encoding '{encoding}', expected one of {DEPTH_ENCODINGS}")
    return encoding


def depth_from_compressed(msg: Any) -> np.ndarray:
    """compressedDepth CompressedImage (16UC1 or 32FC1, png) -> (H, W) float32 metres with 0 where invalid."""
    encoding = _depth_encoding(msg.format)
    raw = as_uint8(msg.data)
    if raw.size <= CONFIG_HEADER.size:
        raise ConversionError(f"depth image: compressedDepth data has {raw.size} bytes, expected a "
                              f"{CONFIG_HEADER.size}-byte header and a png")
    _, quant_a, quant_b = CONFIG_HEADER.unpack(raw[: CONFIG_HEADER.size].tobytes())
    values = _grey_values(_open(raw[CONFIG_HEADER.size:], "png", "depth image"), GREY_MODES, "depth image")
    if encoding == "16UC1":
        return values.astype(np.float32) * np.float32(0.001)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(quant_a) / (values.astype(np.float32) - np.float32(quant_b))
    valid = (values != 0) & np.isfinite(depth) & (depth > 0.0)
    return np.where(valid, depth, np.float32(0.0))


def instances_from_compressed(msg: Any) -> np.ndarray:
    """Instance-mask CompressedImage (png, 8- or 16-bit grey) -> (H, W) int32 ids; jpeg masks are refused."""
    if _codec(msg.format, "instance image") != "png":
        raise ConversionError(f"instance image: format '{msg.format}' is lossy jpeg, masks must be raw or png")
    image = _open(msg.data, "png", "instance image")
    return _grey_values(image, MASK_MODES, "instance image").astype(np.int32)


def _encode(pixels: np.ndarray, codec: str, **options: int) -> np.ndarray:
    """uint8 (H, W, 3) or uint16 (H, W) pixels -> the codec's file bytes as flat uint8 (16-bit grey for uint16)."""
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format=codec.upper(), **options)
    return np.frombuffer(buffer.getvalue(), dtype=np.uint8)


def compressed_colour_data(rgb: np.ndarray, image_format: Literal["jpeg", "png"] = "jpeg",
                           quality: int = 90) -> tuple[str, np.ndarray]:
    """(H, W, 3) uint8 RGB -> (format, data) as compressed_image_transport writes an rgb8 image."""
    pixels = np.ascontiguousarray(rgb)
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ConversionError(f"colour image must be (H, W, 3) uint8, got {pixels.shape} {pixels.dtype}")
    options = {"jpeg": {"quality": quality}, "png": {}}.get(image_format)
    if options is None:
        raise ConversionError(f"colour image format must be jpeg or png, got '{image_format}'")
    return f"rgb8; {image_format} compressed bgr8", _encode(pixels, image_format, **options)


def compressed_depth_data(depth_m: np.ndarray, encoding: Literal["16UC1", "32FC1"] = "16UC1",
                          depth_quantization: float = 100.0, depth_max_m: float = 10.0) -> tuple[str, np.ndarray]:
    """(H, W) metres (0 / NaN invalid) -> (format, data) as compressed_depth_image_transport writes png depth.

    Like the plugin, 16UC1 zeroes millimetres above depth_max_m and 32FC1 zeroes depths from depth_max_m on;
    32FC1 depths too near for uint16 (plugin: undefined) become 0 too."""
    if np.ndim(depth_m) != 2:
        raise ConversionError(f"depth image must be (H, W), got shape {np.shape(depth_m)}")
    if encoding == "16UC1":
        pixels = depth_to_millimetres(np.asarray(depth_m))
        pixels[pixels > min(int(depth_max_m * 1000.0), UINT16_LIMIT - 1)] = 0
        header = CONFIG_HEADER.pack(INV_DEPTH, 0.0, 0.0)
    elif encoding == "32FC1":
        depth = np.asarray(depth_m, dtype=np.float32)
        z0, depth_max = np.float32(depth_quantization), np.float32(depth_max_m)
        quant_a = z0 * (z0 + np.float32(1.0))
        quant_b = np.float32(1.0) - quant_a / depth_max
        valid = (depth > 0.0) & (depth < depth_max)
        inverse = np.zeros(depth.shape, np.float32)
        inverse[valid] = quant_a / depth[valid] + quant_b
        inverse[inverse >= UINT16_LIMIT] = 0.0
        pixels = inverse.astype(np.uint16)  # truncates, as the plugin's float -> uint16 assignment
        header = CONFIG_HEADER.pack(INV_DEPTH, float(quant_a), float(quant_b))
    else:
        raise ConversionError(f"depth encoding must be one of {DEPTH_ENCODINGS}, got '{encoding}'")
    data = np.concatenate([np.frombuffer(header, dtype=np.uint8), _encode(pixels, "png")])
    return f"{encoding}; compressedDepth png", data


def compressed_instances_data(ids: np.ndarray) -> tuple[str, np.ndarray]:
    """(H, W) integer instance ids -> (format, data) as compressed_image_transport writes a 16UC1 png."""
    values = np.asarray(ids)
    if values.ndim != 2 or values.dtype.kind not in "iu":
        raise ConversionError(f"instance ids must be an (H, W) integer array, got {values.shape} {values.dtype}")
    if values.size and (int(values.min()) < 0 or int(values.max()) >= UINT16_LIMIT):
        raise ConversionError(f"instance ids {values.min()}..{values.max()} do not fit a 16-bit png (0..65535)")
    return INSTANCES_FORMAT, _encode(values.astype(np.uint16), "png")


def compressed_image_message_fields(format: str, data: np.ndarray, stamp_ns: int, frame_id: str) -> MessageFields:
    """(format, data) of an encoder above -> sensor_msgs/CompressedImage fields with its header."""
    return MessageFields("sensor_msgs/msg/CompressedImage",
                         {"header": header_fields(stamp_ns, frame_id), "format": format, "data": data})
