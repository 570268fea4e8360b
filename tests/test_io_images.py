"""Image files in: decoding to RGB / grey, and one-line errors naming the file."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration
from ralpmr.io.images import check_image_size, load_stereo_pair, read_image_gray, read_image_rgb


def _bgr(h=6, w=8) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 10, 120, 250  # B, G, R
    return img


def _calib(w, h) -> StereoCalibration:
    K = np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    cam = CameraIntrinsics(K, np.zeros(5))
    return StereoCalibration((w, h), cam, cam, np.eye(3), np.array([-5.0, 0, 0]))


def test_colour_png_is_rgb(tmp_path):
    cv2.imwrite(str(tmp_path / "c.png"), _bgr())
    rgb = read_image_rgb(tmp_path / "c.png")
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0, 0]) == (250, 120, 10)


def test_grey_bgra_and_16_bit_become_rgb_uint8(tmp_path):
    cv2.imwrite(str(tmp_path / "g.png"), np.full((4, 5), 77, np.uint8))
    cv2.imwrite(str(tmp_path / "a.png"), np.dstack([_bgr(), np.full((6, 8), 9, np.uint8)]))
    cv2.imwrite(str(tmp_path / "w.png"), np.array([[0, 1000], [2000, 4000]], np.uint16))
    assert np.all(read_image_rgb(tmp_path / "g.png") == 77)
    assert tuple(read_image_rgb(tmp_path / "a.png")[2, 3]) == (250, 120, 10)
    wide = read_image_rgb(tmp_path / "w.png")
    assert wide.dtype == np.uint8 and wide[1, 1, 0] == 255 and wide[0, 1, 0] == round(1000 * 255 / 4000)


def test_grey_is_the_decoders_conversion(tmp_path):
    cv2.imwrite(str(tmp_path / "c.png"), _bgr())
    grey = read_image_gray(tmp_path / "c.png")
    assert grey.shape == (6, 8) and grey.dtype == np.uint8
    np.testing.assert_array_equal(grey, cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_GRAYSCALE))


@pytest.mark.parametrize("read", [read_image_rgb, read_image_gray])
def test_bad_files_name_the_file(tmp_path, read):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_bytes(b"not an image")
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(InputDataError, match=r"nope\.png: image file not found"):
        read(tmp_path / "nope.png")
    with pytest.raises(InputDataError, match=r"dir\.png: image file not found"):
        read(tmp_path / "dir.png")
    for name in ("empty.png", "text.png"):
        with pytest.raises(InputDataError, match=rf"{name}: unreadable image"):
            read(tmp_path / name)


@pytest.mark.parametrize("read", [read_image_rgb, read_image_gray])
@pytest.mark.parametrize("keep", [0.1, 0.5, 0.999])
def test_a_truncated_png_is_one_line_and_libpng_says_nothing(tmp_path, read, keep, capfd):
    noisy = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)  # incompressible
    _, png = cv2.imencode(".png", noisy)
    (tmp_path / "cut.png").write_bytes(png.tobytes()[: int(png.size * keep)])
    with pytest.raises(InputDataError, match=r"cut\.png: unreadable image \(truncated PNG"):
        read(tmp_path / "cut.png")
    assert capfd.readouterr().err == ""  # libpng printed "PNG input buffer is incomplete" on fd 2


def test_size_check_names_the_file_and_both_sizes(tmp_path):
    cv2.imwrite(str(tmp_path / "left.png"), _bgr(6, 8))
    cv2.imwrite(str(tmp_path / "right.png"), _bgr(6, 7))
    check_image_size(np.zeros((6, 8, 3), np.uint8), _calib(8, 6), "x.png")
    with pytest.raises(InputDataError, match=r"right\.png: image is 7x6 but the calibration is for 8x6"):
        load_stereo_pair(tmp_path / "left.png", tmp_path / "right.png", _calib(8, 6))
    with pytest.raises(InputDataError, match=r"left\.png: image is 8x6 but the calibration is for 9x6"):
        load_stereo_pair(tmp_path / "left.png", tmp_path / "right.png", _calib(9, 6))


@pytest.mark.parametrize("read", [read_image_rgb, read_image_gray])
def test_a_garbled_png_is_one_line_and_libpng_says_nothing(tmp_path, read, capfd):
    # before: libpng printed "libpng error: IDAT: CRC error" on fd 2 above ralpmr's own line
    noisy = np.random.default_rng(1).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    data = bytearray(cv2.imencode(".png", noisy)[1].tobytes())
    data[len(data) // 3 : len(data) // 3 + 64] = bytes(b ^ 0x5A for b in data[len(data) // 3 : len(data) // 3 + 64])
    (tmp_path / "garbled.png").write_bytes(bytes(data))
    with pytest.raises(InputDataError, match=r"garbled\.png: unreadable image \(corrupt PNG: its IDAT chunk fails"):
        read(tmp_path / "garbled.png")
    assert capfd.readouterr().err == ""
