"""Image events: raw encodings with padding and endianness, compressed, lazy decoding."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from tagloc_cli.errors import LogError
from tagloc_cli.logs import ImageEvent, LogWriter, build, images, open_log, typestore_for
from tagloc_cli.logs.events import image_event

T0 = 1_000_000_000
RNG = np.random.default_rng(7)
BGR = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
GRAY16 = RNG.integers(0, 65536, (5, 7), dtype=np.uint16)


def _event(fmt_store: str, array: np.ndarray, encoding: str, **kw: object) -> ImageEvent:
    s = typestore_for(fmt_store)
    msg = build.image(s, T0, "cam", array, encoding, **kw)  # type: ignore[arg-type]
    ev = image_event(msg, "/cam/image_raw", T0)
    assert isinstance(ev, ImageEvent)
    return ev


@pytest.mark.parametrize("pad", [0, 3])
@pytest.mark.parametrize(
    ("encoding", "array"),
    [
        ("bgr8", BGR),
        ("rgb8", BGR[:, :, ::-1]),
        ("bgra8", np.dstack([BGR, np.full((5, 7), 9, np.uint8)])),
        ("rgba8", np.dstack([BGR[:, :, ::-1], np.full((5, 7), 9, np.uint8)])),
    ],
)
def test_colour_encodings_with_padding(encoding: str, array: np.ndarray, pad: int) -> None:
    ev = _event("mcap", array, encoding, row_padding_bytes=pad)
    assert ev.step == 7 * array.shape[2] + pad
    np.testing.assert_array_equal(ev.bgr(), BGR)
    np.testing.assert_array_equal(ev.gray(), cv2.cvtColor(BGR, cv2.COLOR_BGR2GRAY))
    assert (ev.width, ev.height, ev.encoding, ev.compressed) == (7, 5, encoding, False)


@pytest.mark.parametrize("bigendian", [False, True])
def test_mono16_endianness_and_padding(bigendian: bool) -> None:
    ev = _event("ros1", GRAY16, "mono16", row_padding_bytes=2, is_bigendian=bigendian)
    assert ev.is_bigendian is bigendian and ev.step == 16
    np.testing.assert_array_equal(ev.raw(), GRAY16)
    np.testing.assert_array_equal(ev.gray(), (GRAY16 >> 8).astype(np.uint8))
    assert ev.bgr().shape == (5, 7, 3)


def test_mono8_padding() -> None:
    g = BGR[:, :, 0]
    ev = _event("mcap", g, "mono8", row_padding_bytes=5)
    np.testing.assert_array_equal(ev.gray(), g)
    np.testing.assert_array_equal(ev.bgr(), np.dstack([g, g, g]))


def test_corrupt_raw_image_names_topic_and_stamp() -> None:
    ev = _event("mcap", BGR, "bgr8")
    short = ImageEvent(ev.stamp_ns, ev.topic, ev.frame_id, "bgr8", 7, 5, False, ev.data[:50], 21)
    with pytest.raises(LogError, match=r"image on '/cam/image_raw' at stamp 1000000000 ns: corrupt"):
        short.gray()
    odd = ImageEvent(ev.stamp_ns, ev.topic, ev.frame_id, "bayer_rggb8", 7, 5, False, ev.data, 21)
    with pytest.raises(LogError, match="encoding 'bayer_rggb8' not supported"):
        odd.bgr()


def _compressed_log(path: Path, fmt: str) -> None:
    s = typestore_for(fmt)
    ok, jpg = cv2.imencode(".jpg", BGR, [cv2.IMWRITE_JPEG_QUALITY, 100])
    assert ok
    with LogWriter(path, fmt) as w:
        w.add_topic("/a/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        w.write(
            "/a/image_raw/compressed",
            T0,
            build.compressed_image(s, T0, "cam", build.encode_image(BGR, "png"), "png"),
        )
        # format string says jpeg but the data is what counts; then a corrupt frame
        w.write(
            "/a/image_raw/compressed",
            T0 + 1,
            build.compressed_image(s, T0 + 1, "cam", jpg.tobytes(), "rgb8; jpeg compressed bgr8"),
        )
        w.write(
            "/a/image_raw/compressed",
            T0 + 2,
            build.compressed_image(s, T0 + 2, "cam", b"\xff\xd8garbage", "jpeg"),
        )


@pytest.mark.parametrize(("fmt", "name"), [("ros1", "c.bag"), ("mcap", "c.mcap")])
def test_compressed_png_jpeg_and_corrupt(tmp_path: Path, fmt: str, name: str) -> None:
    path = tmp_path / name
    _compressed_log(path, fmt)
    with open_log(path) as r:
        assert r.roles["image"] == "/a/image_raw/compressed"
        png, jpg, bad = list(r.events({"image"}))
    assert isinstance(png, ImageEvent) and png.compressed
    assert (png.encoding, jpg.encoding, png.width, png.height) == ("png", "jpeg", 0, 0)
    np.testing.assert_array_equal(png.bgr(), BGR)
    # libpng's own grey conversion rounds differently from cvtColor by at most 1
    assert np.abs(png.gray().astype(int) - cv2.cvtColor(BGR, cv2.COLOR_BGR2GRAY)).max() <= 1
    # lossy: the event decodes to exactly what OpenCV makes of the stored bytes
    _ok, jpg_bytes = cv2.imencode(".jpg", BGR, [cv2.IMWRITE_JPEG_QUALITY, 100])
    np.testing.assert_array_equal(jpg.bgr(), cv2.imdecode(jpg_bytes, cv2.IMREAD_COLOR))
    np.testing.assert_array_equal(jpg.gray(), cv2.imdecode(jpg_bytes, cv2.IMREAD_GRAYSCALE))
    assert jpg.gray().shape == (5, 7)
    with pytest.raises(LogError, match=r"'/a/image_raw/compressed' at stamp 1000000002 ns: corrupt"):
        bad.gray()
    with pytest.raises(LogError, match="raw\\(\\) needs a raw Image"):
        png.raw()


def test_decoding_is_lazy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "c.mcap"
    _compressed_log(path, "mcap")
    calls: list[bool] = []
    real = images.decode_compressed

    def counting(data: np.ndarray, color: bool, where: str) -> np.ndarray:
        calls.append(color)
        return real(data, color, where)

    monkeypatch.setattr(images, "decode_compressed", counting)
    monkeypatch.setattr(cv2, "imdecode", _forbidden_unless_counted(calls, cv2.imdecode))
    with open_log(path) as r:
        evs = list(r.events({"image"}))
        r.scan_topics()
    assert calls == []  # reading never decodes
    evs[0].gray()
    evs[0].bgr()
    assert calls == [False, True]  # decoded on demand, each call


def _forbidden_unless_counted(calls: list[bool], real):  # type: ignore[no-untyped-def]
    def imdecode(buf: np.ndarray, flag: int) -> np.ndarray:
        assert calls, "cv2.imdecode called while reading"
        return real(buf, flag)

    return imdecode


def test_compressed_encoding_sniffing() -> None:
    assert images.compressed_encoding(np.frombuffer(b"\x89PNG....", np.uint8), "jpeg") == "png"
    assert images.compressed_encoding(np.frombuffer(b"\xff\xd8\xff\xe0", np.uint8), "png") == "jpeg"
    assert images.compressed_encoding(np.frombuffer(b"????", np.uint8), "bgr8; png compressed") == "png"
