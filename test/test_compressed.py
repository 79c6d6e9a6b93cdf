"""CompressedImage decoding and encoding (colour jpeg/png, compressedDepth png, png instance masks) on rosbags
messages, with payloads written by pillow the way image_transport's cv::imencode writes them."""

from __future__ import annotations

import array
import io
import struct
from collections.abc import Callable

import numpy as np
import pytest
from PIL import Image
from rosbags.typesys import Stores, get_typestore

from byenc_ros.bag_io import bag_message
from byenc_ros.compressed import (
    compressed_colour_data,
    compressed_depth_data,
    compressed_image_message_fields,
    compressed_instances_data,
    depth_from_compressed,
    instances_from_compressed,
    rgb_from_compressed,
)
from byenc_ros.conversions import ConversionError

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPES = TYPESTORE.types
Header = TYPES["std_msgs/msg/Header"]
Time = TYPES["builtin_interfaces/msg/Time"]
CompressedImage = TYPES["sensor_msgs/msg/CompressedImage"]

Q, DEPTH_MAX = 100.0, 10.0
QUANT_A, QUANT_B = Q * (Q + 1.0), 1.0 - Q * (Q + 1.0) / DEPTH_MAX  # 10100, -1009: exact in float32


def message(image_format: str, data: bytes | np.ndarray) -> object:
    """A rosbags CompressedImage with every field set."""
    payload = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else data
    return CompressedImage(header=Header(stamp=Time(sec=5, nanosec=7), frame_id="cam"), format=image_format,
                           data=payload)


def file_bytes(pixels: np.ndarray, codec: str, **options: int) -> bytes:
    """An image file written by pillow, independently of the module's encoders."""
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format=codec, **options)
    return buffer.getvalue()


def png_ihdr(data: bytes | np.ndarray) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG file's IHDR chunk."""
    head = bytes(data[:26])
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", head[16:26])
    return width, height, bit_depth, colour_type


def smooth_rgb(height: int = 48, width: int = 64) -> np.ndarray:
    """Gradients that differ per channel, so a swapped channel order shows."""
    y, x = np.mgrid[0:height, 0:width]
    return np.dstack([40 + 3 * x, 30 + 4 * y, np.full_like(x, 200)]).astype(np.uint8)


# ---- colour -------------------------------------------------------------------------------------------------------


def test_png_colour_round_trips_exactly():
    rgb = np.random.default_rng(0).integers(0, 256, (30, 41, 3), dtype=np.uint8)
    image_format, data = compressed_colour_data(rgb, "png")
    assert image_format == "rgb8; png compressed bgr8"
    assert data.dtype == np.uint8 and data.ndim == 1
    assert png_ihdr(data) == (41, 30, 8, 2)
    decoded = rgb_from_compressed(message(image_format, data))
    assert decoded.dtype == np.uint8 and decoded.shape == (30, 41, 3)
    np.testing.assert_array_equal(decoded, rgb)


def test_jpeg_colour_round_trip_is_close_on_a_smooth_image():
    rgb = smooth_rgb()
    image_format, data = compressed_colour_data(rgb, "jpeg", quality=90)
    assert image_format == "rgb8; jpeg compressed bgr8"
    assert bytes(data[:2]) == b"\xff\xd8"
    decoded = rgb_from_compressed(message(image_format, data))
    assert decoded.shape == rgb.shape and decoded.dtype == np.uint8
    error = np.abs(decoded.astype(np.int16) - rgb.astype(np.int16))
    assert error.mean() < 2.0
    assert error.reshape(-1, 3).mean(axis=0).max() < 3.0


@pytest.mark.parametrize("image_format", ["jpeg", "bgr8; jpeg compressed bgr8", "rgb8; jpeg compressed bgr8"])
def test_jpeg_from_another_writer_keeps_true_colour_order(image_format: str):
    rgb = smooth_rgb()
    decoded = rgb_from_compressed(message(image_format, file_bytes(rgb, "JPEG", quality=95)))
    assert np.abs(decoded.astype(np.int16) - rgb.astype(np.int16)).mean() < 2.0


def test_grey_jpeg_gives_three_equal_channels():
    grey = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (16, 1))
    decoded = rgb_from_compressed(message("mono8; jpeg compressed mono8", file_bytes(grey, "JPEG", quality=95)))
    assert decoded.shape == (16, 64, 3)
    np.testing.assert_array_equal(decoded[:, :, 0], decoded[:, :, 1])
    np.testing.assert_array_equal(decoded[:, :, 0], decoded[:, :, 2])
    assert np.abs(decoded[:, :, 0].astype(np.int16) - grey).mean() < 2.0


def test_grey_and_rgba_png_give_exact_rgb():
    rng = np.random.default_rng(3)
    grey = rng.integers(0, 256, (9, 11), dtype=np.uint8)
    np.testing.assert_array_equal(rgb_from_compressed(message("mono8; png compressed ", file_bytes(grey, "PNG"))),
                                  np.dstack([grey, grey, grey]))
    rgba = rng.integers(0, 256, (9, 11, 4), dtype=np.uint8)
    decoded = rgb_from_compressed(message("bgra8; png compressed bgra8", file_bytes(rgba, "PNG")))
    np.testing.assert_array_equal(decoded, rgba[:, :, :3])


@pytest.mark.parametrize("container", [bytes, list, lambda raw: array.array("B", raw)])
def test_data_field_may_be_bytes_list_or_array(container: Callable[[bytes], object]):
    rgb = np.random.default_rng(4).integers(0, 256, (5, 6, 3), dtype=np.uint8)
    image_format, data = compressed_colour_data(rgb, "png")
    msg = message(image_format, data)
    msg.data = container(data.tobytes())
    np.testing.assert_array_equal(rgb_from_compressed(msg), rgb)


def test_codec_comes_from_the_format_not_the_bytes():
    rgb = smooth_rgb(8, 8)
    with pytest.raises(ConversionError, match="colour image: corrupt jpeg data"):
        rgb_from_compressed(message("rgb8; jpeg compressed bgr8", file_bytes(rgb, "PNG")))
    with pytest.raises(ConversionError, match="colour image: corrupt png data"):
        rgb_from_compressed(message("rgb8; png compressed bgr8", file_bytes(rgb, "JPEG")))


def test_corrupt_jpeg_raises():
    jpeg = file_bytes(smooth_rgb(), "JPEG", quality=90)
    with pytest.raises(ConversionError, match=r"(?i)colour image: corrupt jpeg data \(.*truncated"):
        rgb_from_compressed(message("jpeg", jpeg[: len(jpeg) // 2]))
    with pytest.raises(ConversionError, match="colour image: corrupt jpeg data"):
        rgb_from_compressed(message("jpeg", jpeg[:2] + bytes(40) + jpeg[42:]))


def test_truncated_png_raises():
    rgb = np.random.default_rng(5).integers(0, 256, (40, 50, 3), dtype=np.uint8)
    png = file_bytes(rgb, "PNG")
    with pytest.raises(ConversionError, match=r"colour image: corrupt png data \(.*truncated"):
        rgb_from_compressed(message("png", png[: int(len(png) * 0.6)]))


@pytest.mark.parametrize("image_format", ["rgb8", "rgb8; tiff compressed ", "16UC1; compressedDepth png"])
def test_colour_format_without_jpeg_or_png_is_refused(image_format: str):
    with pytest.raises(ConversionError, match="colour image: format"):
        rgb_from_compressed(message(image_format, file_bytes(smooth_rgb(4, 4), "PNG")))


def test_sixteen_bit_grey_png_is_not_colour():
    with pytest.raises(ConversionError, match="pixel mode I;16"):
        rgb_from_compressed(message("mono16; png compressed ", file_bytes(np.zeros((3, 3), np.uint16), "PNG")))


def test_colour_encoder_refuses_bad_input():
    with pytest.raises(ConversionError, match=r"\(H, W, 3\) uint8"):
        compressed_colour_data(np.zeros((4, 4), np.uint8))
    with pytest.raises(ConversionError, match="jpeg or png"):
        compressed_colour_data(np.zeros((4, 4, 3), np.uint8), "webp")


# ---- depth --------------------------------------------------------------------------------------------------------


def test_depth_16uc1_round_trips_to_the_millimetre():
    millimetres = np.random.default_rng(6).integers(1, 10_000, (12, 15))
    depth = (millimetres / 1000.0).astype(np.float32)
    depth[0, :3] = [0.0, np.nan, 10.5]  # invalid, invalid, beyond depth_max -> dropped like the plugin
    depth[1, 0] = 10.0  # depth_max itself is kept (the plugin drops only millimetres above it)
    image_format, data = compressed_depth_data(depth, "16UC1")
    assert image_format == "16UC1; compressedDepth png"
    assert bytes(data[:12]) == struct.pack("<iff", 0, 0.0, 0.0)
    assert png_ihdr(data[12:]) == (15, 12, 16, 0)
    decoded = depth_from_compressed(message(image_format, data))
    assert decoded.dtype == np.float32 and decoded.shape == depth.shape
    expected = millimetres.copy()
    expected[0, :3] = 0
    expected[1, 0] = 10_000
    np.testing.assert_array_equal(np.rint(decoded * 1000.0).astype(np.int64), expected)
    np.testing.assert_array_equal(decoded == 0.0, expected == 0)


def test_depth_32fc1_round_trips_within_the_quantisation_error():
    rng = np.random.default_rng(7)
    depth = rng.uniform(0.3, 9.99, (40, 50)).astype(np.float32)
    image_format, data = compressed_depth_data(depth, "32FC1", depth_quantization=Q, depth_max_m=DEPTH_MAX)
    assert image_format == "32FC1; compressedDepth png"
    assert bytes(data[:12]) == struct.pack("<iff", 0, QUANT_A, QUANT_B)
    assert png_ihdr(data[12:]) == (50, 40, 16, 0)
    decoded = depth_from_compressed(message(image_format, data)).astype(np.float64)
    d = depth.astype(np.float64)
    # v = trunc(A / d + B) loses up to one step of inverse depth: d' - d <= d^2 / (A - d) (truncation only lengthens)
    bound = d**2 / (QUANT_A - d) + 1e-5 * d
    error = decoded - d
    assert np.all(np.abs(error) <= bound), float(np.max(np.abs(error) - bound))
    assert np.all(error >= -1e-5 * d)


def test_depth_32fc1_exact_steps_and_invalid_values():
    depth = np.array([[1.0, 2.0, 5.0, 10.0], [0.0, np.nan, -1.0, 0.1]], np.float32)
    image_format, data = compressed_depth_data(depth, "32FC1")
    quantised = np.asarray(Image.open(io.BytesIO(data[12:].tobytes())))
    # A / d + B = 10100 / d - 1009; d >= depth_max, invalid depths and those nearer than 65535 allows give 0
    np.testing.assert_array_equal(quantised, [[9091, 4041, 1011, 0], [0, 0, 0, 0]])
    np.testing.assert_array_equal(depth_from_compressed(message(image_format, data)),
                                  [[1.0, 2.0, 5.0, 0.0], [0.0, 0.0, 0.0, 0.0]])


@pytest.mark.parametrize("image_format", ["32FC1; compressedDepth png", "32FC1; compressedDepth"])
def test_hand_built_compressed_depth_32fc1_decodes_as_specified(image_format: str):
    quantised = np.array([[0, 13, 53], [503, 3, 65535]], np.uint16)
    data = struct.pack("<iff", 0, 500.0, 3.0) + file_bytes(quantised, "PNG")
    decoded = depth_from_compressed(message(image_format, data))
    assert decoded.dtype == np.float32
    np.testing.assert_allclose(decoded, [[0.0, 50.0, 10.0], [1.0, 0.0, 500.0 / 65532.0]], rtol=1e-6)


def test_hand_built_compressed_depth_16uc1_ignores_the_quantisation_parameters():
    millimetres = np.array([[0, 1], [1500, 65535]], np.uint16)
    data = struct.pack("<iff", 0, float("nan"), 1e30) + file_bytes(millimetres, "PNG")
    decoded = depth_from_compressed(message("16UC1; compressedDepth png", data))
    np.testing.assert_allclose(decoded, [[0.0, 0.001], [1.5, 65.535]], rtol=1e-6)


def test_compressed_depth_rvl_is_refused():
    data = struct.pack("<iff", 0, QUANT_A, QUANT_B) + bytes(32)
    with pytest.raises(ConversionError, match="compressedDepth rvl is not supported, record png"):
        depth_from_compressed(message("32FC1; compressedDepth rvl", data))


@pytest.mark.parametrize("image_format", ["16UC1; png compressed ", "rgb8; jpeg compressed bgr8",
                                          "16UC1; compressedDepth tiff"])
def test_non_compressed_depth_formats_are_refused(image_format: str):
    _, data = compressed_depth_data(np.ones((3, 3), np.float32))
    with pytest.raises(ConversionError, match="is not compressedDepth png"):
        depth_from_compressed(message(image_format, data))


def test_compressed_depth_encoding_must_be_16uc1_or_32fc1():
    _, data = compressed_depth_data(np.ones((3, 3), np.float32))
    with pytest.raises(ConversionError, match="depth image has encoding 'mono8'"):
        depth_from_compressed(message("mono8; compressedDepth png", data))
    with pytest.raises(ConversionError, match="depth encoding must be one of"):
        compressed_depth_data(np.ones((3, 3), np.float32), "32SC1")


@pytest.mark.parametrize("size", [0, 8, 12])
def test_compressed_depth_without_header_and_png_raises(size: int):
    with pytest.raises(ConversionError, match=f"has {size} bytes, expected a 12-byte header"):
        depth_from_compressed(message("16UC1; compressedDepth png", struct.pack("<iff", 0, 1.0, 2.0)[:size]))


def test_compressed_depth_with_a_corrupt_png_raises():
    _, data = compressed_depth_data(np.random.default_rng(8).uniform(0.5, 5.0, (30, 30)), "32FC1")
    with pytest.raises(ConversionError, match="depth image: corrupt png data"):
        depth_from_compressed(message("32FC1; compressedDepth png", data[: len(data) // 2]))


# ---- instance masks -----------------------------------------------------------------------------------------------


def test_instances_16bit_png_round_trips_exactly():
    ids = np.random.default_rng(9).integers(0, 65536, (17, 23))
    ids[0, :4] = [0, 255, 256, 65535]
    image_format, data = compressed_instances_data(ids)
    assert image_format == "16UC1; png compressed "
    assert png_ihdr(data) == (23, 17, 16, 0)
    decoded = instances_from_compressed(message(image_format, data))
    assert decoded.dtype == np.int32
    np.testing.assert_array_equal(decoded, ids)


@pytest.mark.parametrize("image_format", ["png", "mono8; png compressed mono8", "mono8; png compressed "])
def test_instances_8bit_png_decode(image_format: str):
    ids = np.random.default_rng(10).integers(0, 256, (6, 7), dtype=np.uint8)
    np.testing.assert_array_equal(instances_from_compressed(message(image_format, file_bytes(ids, "PNG"))), ids)


def test_instances_from_palette_and_one_bit_pngs():
    ids = np.array([[0, 3, 7], [200, 1, 0]], np.uint8)
    palette = Image.frombytes("P", (3, 2), ids.tobytes())
    palette.putpalette(np.random.default_rng(11).integers(0, 256, 768, dtype=np.uint8).tobytes())
    buffer = io.BytesIO()
    palette.save(buffer, format="PNG")
    np.testing.assert_array_equal(instances_from_compressed(message("png", buffer.getvalue())), ids)
    binary = ids > 2
    np.testing.assert_array_equal(instances_from_compressed(message("png", file_bytes(binary, "PNG"))), binary)


def test_jpeg_instance_mask_is_refused():
    jpeg = file_bytes(np.zeros((8, 8), np.uint8), "JPEG")
    with pytest.raises(ConversionError, match="masks must be raw or png"):
        instances_from_compressed(message("mono8; jpeg compressed mono8", jpeg))


def test_colour_png_instance_mask_is_refused():
    with pytest.raises(ConversionError, match="instance image: png has pixel mode RGB"):
        instances_from_compressed(message("png", file_bytes(np.zeros((4, 4, 3), np.uint8), "PNG")))


@pytest.mark.parametrize("bad", [[[0, 65536]], [[-1, 2]]])
def test_instance_ids_outside_16_bits_are_refused(bad: list[list[int]]):
    with pytest.raises(ConversionError, match="do not fit a 16-bit png"):
        compressed_instances_data(np.array(bad, np.int64))


# ---- messages -----------------------------------------------------------------------------------------------------


def test_cdr_round_trip_decodes_every_kind():
    rng = np.random.default_rng(12)
    rgb = rng.integers(0, 256, (10, 12, 3), dtype=np.uint8)
    depth = (rng.integers(200, 9000, (10, 12)) / 1000.0).astype(np.float32)
    ids = rng.integers(0, 1000, (10, 12))
    decoders = []
    for (image_format, data), decode in [(compressed_colour_data(rgb, "png"), rgb_from_compressed),
                                         (compressed_depth_data(depth, "16UC1"), depth_from_compressed),
                                         (compressed_instances_data(ids), instances_from_compressed)]:
        raw = TYPESTORE.serialize_cdr(message(image_format, data), CompressedImage.__msgtype__)
        back = TYPESTORE.deserialize_cdr(raw, CompressedImage.__msgtype__)
        assert isinstance(back.data, np.ndarray) and back.format == image_format
        decoders.append(decode(back))
    np.testing.assert_array_equal(decoders[0], rgb)
    np.testing.assert_allclose(decoders[1], depth, atol=5e-4)
    np.testing.assert_array_equal(decoders[2], ids)


def test_message_fields_build_a_decodable_compressed_image():
    ids = np.arange(12).reshape(3, 4) * 300
    fields = compressed_image_message_fields(*compressed_instances_data(ids), 5_000_000_007, "cam")
    assert fields.type_name == "sensor_msgs/msg/CompressedImage"
    msg = bag_message(fields)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (5, 7, "cam")
    assert msg.format == "16UC1; png compressed "
    np.testing.assert_array_equal(instances_from_compressed(msg), ids)
