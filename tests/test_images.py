"""Image I/O: straight alpha survives a write/read round trip up to the file's quantisation."""

import numpy as np
import pytest

from moenerf.data.images import ImageReadError, ImageWriteError, read_image, write_image


def _rgba(height=6, width=9, seed=0):
    rng = np.random.default_rng(seed)
    image = rng.random((height, width, 4)).astype(np.float32)
    image[:, :3, 3] = 0.0  # transparent columns with colour that must survive
    image[:, 3:5, 3] = rng.uniform(0.0, 0.05, (height, 2))  # low alpha: premultiplying would lose colour here
    return image


@pytest.mark.parametrize(
    "name, bits, tolerance",
    [("a.png", 8, 1 / 510 + 1e-7), ("a.png", 16, 1 / 131070 + 1e-7), ("a.exr", 16, 2.5e-4), ("a.exr", 32, 0.0)],
)
def test_rgba_round_trip_keeps_straight_alpha(tmp_path, name, bits, tolerance):
    image = _rgba()
    write_image(tmp_path / name, image, bits=bits)
    back = read_image(tmp_path / name)
    assert back.dtype == np.float32 and back.shape == image.shape
    assert np.abs(back - image).max() <= tolerance
    transparent = image[..., 3] == 0.0
    # colour where alpha is 0 is kept, not zeroed (the premultiplied default would zero it)
    assert np.abs(back[transparent][:, :3] - image[transparent][:, :3]).max() <= tolerance
    assert back[transparent][:, :3].max() > 0.5


def test_png8_rounds_to_nearest_level(tmp_path):
    values = np.linspace(0.0, 1.0, 256 * 3, dtype=np.float32).reshape(1, -1, 1).repeat(3, axis=2)
    write_image(tmp_path / "g.png", values)
    back = read_image(tmp_path / "g.png")
    levels = np.round(values.astype(np.float64) * 255.0)
    assert np.array_equal(np.round(back.astype(np.float64) * 255.0), levels)
    assert np.abs(back - levels / 255.0).max() < 1e-7


@pytest.mark.parametrize("channels", [1, 2, 3])
def test_fewer_channels_round_trip(tmp_path, channels):
    image = _rgba()[..., :channels]
    write_image(tmp_path / "c.png", image, bits=16)
    back = read_image(tmp_path / "c.png")
    assert back.shape == image.shape
    assert np.abs(back - image).max() <= 1 / 131070 + 1e-7


def test_png_clamps_and_exr_keeps_out_of_range(tmp_path):
    image = np.array([[[-0.5, 0.5, 2.0, 1.0]]], dtype=np.float32)
    write_image(tmp_path / "x.png", image)
    write_image(tmp_path / "x.exr", image, bits=32)
    assert np.allclose(read_image(tmp_path / "x.png"), [[[0.0, 128 / 255, 1.0, 1.0]]])
    assert np.array_equal(read_image(tmp_path / "x.exr"), image)


def test_missing_file_names_it(tmp_path):
    with pytest.raises(ImageReadError, match="nope.png"):
        read_image(tmp_path / "nope.png")


@pytest.mark.parametrize("content", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n\x00\x00"])
def test_unreadable_file_names_it(tmp_path, content):
    path = tmp_path / "broken.png"
    path.write_bytes(content)
    with pytest.raises(ImageReadError, match="broken.png") as info:
        read_image(path)
    assert "\n" not in str(info.value)


def test_truncated_png_names_it(tmp_path):
    write_image(tmp_path / "full.png", _rgba(32, 32))
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError, match="cut.png"):
        read_image(tmp_path / "cut.png")


def test_write_rejects_bad_input(tmp_path):
    with pytest.raises(ImageWriteError, match="unsupported"):
        write_image(tmp_path / "a.bmp", _rgba())
    with pytest.raises(ImageWriteError, match="channels"):
        write_image(tmp_path / "a.png", np.zeros((2, 2, 5)))
    with pytest.raises(ImageWriteError, match="bit depth"):
        write_image(tmp_path / "a.png", _rgba(), bits=12)
