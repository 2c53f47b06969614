"""Image and pose message conversion (all encodings, padded rows, big-endian, corrupt JPEG), without rclpy."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from psmnet_ros.image_conversion import (ENCODINGS, ImageConversionError, check_pair_shapes,
                                         compressed_msg_to_rgb, image_msg_to_rgb, rgb_to_compressed_fields,
                                         rgb_to_image_fields)
from psmnet_ros.msg_types import typestore_types
from psmnet_ros.pose_conversion import (UNUSED_AXIS_VARIANCE, PoseConversionError, covariance_3x3,
                                        covariance_6x6, make_layout_marker, make_polygon_stamped, make_pose,
                                        make_pose_with_covariance, polygon_msg_to_array, pose_msg_to_xyyaw)

TS = get_typestore(Stores.ROS2_JAZZY)
TYPES = typestore_types(TS)


def _rgb(h=6, w=12, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _img(**fields):
    return SimpleNamespace(**fields)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "8UC3", "8UC4", "rgb16", "bgr16",
                                      "rgba16", "bgra16", "16UC3"])
@pytest.mark.parametrize("padding", [0, 6])
@pytest.mark.parametrize("bigendian", [False, True])
def test_colour_encodings_round_trip(encoding, padding, bigendian):
    rgb = _rgb()
    fields = rgb_to_image_fields(rgb, encoding, row_padding=padding, bigendian=bigendian)
    assert fields["step"] == rgb.shape[1] * ENCODINGS[encoding][0].itemsize * ENCODINGS[encoding][1] + padding
    out = image_msg_to_rgb(_img(**fields))
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    np.testing.assert_array_equal(out, rgb)


@pytest.mark.parametrize("encoding", ["mono8", "8UC1", "mono16", "16UC1", "32FC1"])
@pytest.mark.parametrize("bigendian", [False, True])
def test_mono_encodings_are_grey_rgb(encoding, bigendian):
    rgb = _rgb()
    out = image_msg_to_rgb(_img(**rgb_to_image_fields(rgb, encoding, row_padding=4, bigendian=bigendian)))
    assert out.shape == rgb.shape
    assert np.all(out[..., 0] == out[..., 1]) and np.all(out[..., 1] == out[..., 2])
    grey = (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2])
    assert np.max(np.abs(out[..., 0].astype(float) - grey)) <= 1.5


def test_big_endian_16_bit_is_read_as_big_endian():
    # a single 16-bit pixel 0x1234 in big-endian bytes: the high byte 0x12 survives the reduction to 8 bits
    msg = _img(height=1, width=1, encoding="mono16", is_bigendian=1, step=2, data=bytes([0x12, 0x34]))
    assert image_msg_to_rgb(msg)[0, 0, 0] == 0x12
    msg.is_bigendian = 0
    assert image_msg_to_rgb(msg)[0, 0, 0] == 0x34


def test_rosbags_and_array_data_types_are_accepted():
    import array
    rgb = _rgb()
    f = rgb_to_image_fields(rgb, "rgb8")
    for data in (f["data"], f["data"].tobytes(), array.array("B", f["data"].tobytes())):
        np.testing.assert_array_equal(image_msg_to_rgb(_img(**{**f, "data": data})), rgb)
    msg = TS.types["sensor_msgs/msg/Image"](header=None, **f)
    np.testing.assert_array_equal(image_msg_to_rgb(msg), rgb)


@pytest.mark.parametrize("change, kind", [
    ({"encoding": "yuv422"}, "unknown_encoding"),
    ({"encoding": "bayer_rggb8"}, "unknown_encoding"),
    ({"step": 5}, "bad_step"),
    ({"height": 0}, "empty_image"),
    ({"data": np.zeros(10, np.uint8)}, "short_data"),
])
def test_bad_raw_images_are_refused_with_a_reason(change, kind):
    fields = {**rgb_to_image_fields(_rgb(), "rgb8"), **change}
    with pytest.raises(ImageConversionError) as err:
        image_msg_to_rgb(_img(**fields))
    assert err.value.kind == kind
    assert str(err.value)


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_compressed_round_trip(fmt):
    rgb = np.zeros((32, 64, 3), np.uint8)
    rgb[:, :32] = (200, 30, 10)
    rgb[:, 32:] = (10, 40, 220)
    out = compressed_msg_to_rgb(_img(**rgb_to_compressed_fields(rgb, fmt)))
    assert out.shape == rgb.shape
    assert np.abs(out.astype(int) - rgb).mean() < (3 if fmt == "jpeg" else 0.001)
    # a colour checks the channel order (red stays red)
    assert out[16, 10, 0] > 150 and out[16, 10, 2] < 60


def test_compressed_with_empty_format_still_decodes():
    f = rgb_to_compressed_fields(_rgb(16, 32), "png")
    np.testing.assert_array_equal(compressed_msg_to_rgb(_img(format="", data=f["data"])), _rgb(16, 32))


@pytest.mark.parametrize("data", [b"", b"\xff\xd8\xff\xe0 this is not a jpeg", None])
def test_corrupt_compressed_is_refused(data):
    if data is None:  # a truncated real JPEG
        data = rgb_to_compressed_fields(_rgb(64, 128), "jpeg")["data"][:40].tobytes()
    with pytest.raises(ImageConversionError) as err:
        compressed_msg_to_rgb(_img(format="jpeg", data=data))
    assert err.value.kind == "corrupt_compressed"


def test_pair_shape_checks():
    check_pair_shapes(_rgb(8, 16), _rgb(8, 16))
    with pytest.raises(ImageConversionError) as err:
        check_pair_shapes(_rgb(8, 16), _rgb(16, 32))
    assert err.value.kind == "size_mismatch"
    with pytest.raises(ImageConversionError) as err:
        check_pair_shapes(_rgb(8, 12), _rgb(8, 12))
    assert err.value.kind == "not_2to1"


def test_pose_round_trip_and_refusals():
    pose = make_pose(TYPES, (1.5, -0.25, 2.0))
    np.testing.assert_allclose(pose_msg_to_xyyaw(pose).xyyaw, [1.5, -0.25, 2.0], atol=1e-12)
    pose.position.z = 0.3
    res = pose_msg_to_xyyaw(pose)
    assert res.ignored and "z=" in res.ignored[0]
    nan_pose = make_pose(TYPES, (float("nan"), 0.0, 0.0))
    with pytest.raises(PoseConversionError) as err:
        pose_msg_to_xyyaw(nan_pose)
    assert err.value.kind == "nan_pose"
    tilted = make_pose(TYPES, (0.0, 0.0, 0.0))
    s = math.sin(math.radians(20) / 2)
    tilted.orientation.x, tilted.orientation.w = s, math.cos(math.radians(20) / 2)
    with pytest.raises(PoseConversionError) as err:
        pose_msg_to_xyyaw(tilted)
    assert err.value.kind == "non_planar_pose"
    zero = make_pose(TYPES, (0.0, 0.0, 0.0))
    zero.orientation.w = 0.0
    with pytest.raises(PoseConversionError) as err:
        pose_msg_to_xyyaw(zero)
    assert err.value.kind == "bad_quaternion"


def test_covariance_layout():
    cov3 = np.array([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]])
    c36 = covariance_6x6(cov3)
    full = c36.reshape(6, 6)
    assert full[0, 0] == 1.0 and full[1, 1] == 2.0 and full[5, 5] == 3.0 and full[0, 5] == 0.2 and full[5, 1] == 0.3
    assert full[2, 2] == full[3, 3] == full[4, 4] == UNUSED_AXIS_VARIANCE
    np.testing.assert_array_equal(covariance_3x3(c36), cov3)


def test_output_messages_serialise_with_rosbags():
    poly = np.array([[2.0, 1.0], [-1.0, 1.0], [-1.0, -2.0], [2.0, -2.0]])
    pwc = make_pose_with_covariance(TYPES, 5 * 10**9 + 7, "pano_a", (0.5, 0.1, 0.3), np.eye(3) * 0.01)
    layout = make_polygon_stamped(TYPES, 5 * 10**9 + 7, "pano_a", poly, 1.6)
    marker = make_layout_marker(TYPES, 5 * 10**9 + 7, "pano_a", poly, 1.6)
    for msg in (pwc, layout, marker):
        back = TS.deserialize_cdr(TS.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)
        assert back.header.stamp.sec == 5 and back.header.stamp.nanosec == 7 and back.header.frame_id == "pano_a"
    np.testing.assert_allclose(polygon_msg_to_array(layout), poly, atol=1e-6)
    assert all(p.z == pytest.approx(-1.6) for p in layout.polygon.points)
    assert len(marker.points) == 5 and marker.points[0] == marker.points[-1] and marker.type == 4
    assert marker.color.a > 0 and marker.pose.orientation.w == 1.0 and marker.scale.x > 0
    assert make_layout_marker(TYPES, 0, "a", np.zeros((0, 2)), 1.0).action == 2  # DELETE when empty


def test_pose_guesses_beyond_the_range_are_refused():
    def pose(x, y):
        return SimpleNamespace(position=SimpleNamespace(x=x, y=y, z=0.0),
                               orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0))

    assert pose_msg_to_xyyaw(pose(1e30, 0.0)).xyyaw[0] == 1e30  # no range given: no check here
    for x, y in ((1e30, 0.0), (1e300, 1e300), (71.0, 71.0)):
        with pytest.raises(PoseConversionError, match="max_pose_translation_m") as err:
            pose_msg_to_xyyaw(pose(x, y), max_translation_m=100.0)
        assert err.value.kind == "pose_out_of_range"
    np.testing.assert_allclose(pose_msg_to_xyyaw(pose(60.0, -79.0), max_translation_m=100.0).xyyaw, [60, -79, 0])


def test_image_limits_of_prepare_pair():
    import cv2

    from psmnet_ros.pair_processing import BadInput, prepare_pair

    def header(frame):
        return SimpleNamespace(frame_id=frame, stamp=SimpleNamespace(sec=1, nanosec=0))

    def raw(rgb, frame):
        return _img(header=header(frame), **rgb_to_image_fields(rgb, "rgb8"))

    guess = SimpleNamespace(header=header("a"), pose=SimpleNamespace(
        position=SimpleNamespace(x=1.0, y=0.0, z=0.0), orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)))
    small = _rgb(h=8, w=16)
    assert prepare_pair(raw(small, "a"), raw(small, "b"), guess).anchor_rgb.shape == (8, 16, 3)
    with pytest.raises(BadInput, match="at least 64 rows") as err:
        prepare_pair(raw(small, "a"), raw(small, "b"), guess, min_image_rows=64)
    assert err.value.kind == "too_small"
    with pytest.raises(BadInput, match="above the limit of 100") as err:
        prepare_pair(raw(small, "a"), raw(small, "b"), guess, max_image_pixels=100)
    assert err.value.kind == "too_large"
    png = SimpleNamespace(header=header("a"), format="png", data=cv2.imencode(".png", small)[1].tobytes())
    with pytest.raises(BadInput, match="above the limit of 100") as err:
        prepare_pair(png, png, guess, max_image_pixels=100)
    assert err.value.kind == "too_large"
    with pytest.raises(BadInput, match="max_pose_translation_m = 0.5") as err:
        prepare_pair(raw(small, "a"), raw(small, "b"), guess, max_translation_m=0.5)
    assert err.value.kind == "pose_out_of_range"
