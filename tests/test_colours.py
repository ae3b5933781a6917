"""Colours written to another format are converted to its convention, and only losslessly."""

import numpy as np
import pytest

import hsurf
from hsurf import io
from hsurf.io import colours

from conftest import shared_data

N = 64


def _points() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(N, 3))


def _eight_bit(seed: int = 1, alpha: bool = False) -> dict[str, np.ndarray]:
    gen = np.random.default_rng(seed)
    names = ["red", "green", "blue", "alpha"] if alpha else ["red", "green", "blue"]
    channels = {name: gen.integers(0, 256, N).astype(np.uint8) for name in names}
    channels["red"][:2] = [0, 255]  # both ends of the range
    return channels


def _packed(channels: dict[str, np.ndarray]) -> np.ndarray:
    """PCL's packing, written out independently of the module: 0xAARRGGBB as float32 bits."""
    bits = [(int(channels.get("alpha", np.zeros(N, np.uint8))[i]) << 24)
            | (int(channels["red"][i]) << 16) | (int(channels["green"][i]) << 8)
            | int(channels["blue"][i]) for i in range(N)]
    return np.array(bits, np.uint32).view(np.float32)


def test_eight_bit_colours_fill_the_16_bit_range_in_las_and_come_back(tmp_path):
    points, channels = _points(), _eight_bit()
    hsurf.write(tmp_path / "c.ply", points, attributes=channels)
    _, from_ply = hsurf.read(tmp_path / "c.ply")
    hsurf.write(tmp_path / "c.las", points, attributes=from_ply)
    _, from_las = hsurf.read(tmp_path / "c.las")
    for name in ("red", "green", "blue"):
        assert from_las[name].dtype == np.uint16
        np.testing.assert_array_equal(from_las[name], channels[name].astype(np.uint16) * 257)
    assert from_las["red"][0] == 0 and from_las["red"][1] == 65535
    assert from_las[io.LAS_SOURCE].header.point_format.id == 7  # the format with RGB
    hsurf.write(tmp_path / "back.ply", points, attributes=from_las)
    _, back = hsurf.read(tmp_path / "back.ply")
    for name in ("red", "green", "blue"):
        assert back[name].dtype == np.uint8, name
        np.testing.assert_array_equal(back[name], channels[name])


@pytest.mark.parametrize("alpha", [False, True])
def test_packed_pcd_colours_unpack_for_ply_and_las(tmp_path, alpha):
    points, channels = _points(), _eight_bit(alpha=alpha)
    name = "rgba" if alpha else "rgb"
    hsurf.write(tmp_path / "c.pcd", points, attributes={name: _packed(channels), "i": np.ones(N)})
    _, from_pcd = hsurf.read(tmp_path / "c.pcd")
    hsurf.write(tmp_path / "c.ply", points, attributes=from_pcd)
    _, ply = hsurf.read(tmp_path / "c.ply")
    assert name not in ply
    for channel, values in channels.items():
        assert ply[channel].dtype == np.uint8, channel
        np.testing.assert_array_equal(ply[channel], values, err_msg=channel)
    np.testing.assert_array_equal(ply["i"], 1)  # other attributes are kept
    hsurf.write(tmp_path / "c.las", points, attributes=from_pcd)
    _, las = hsurf.read(tmp_path / "c.las")
    for channel in ("red", "green", "blue"):
        np.testing.assert_array_equal(las[channel], channels[channel].astype(np.uint16) * 257)
    if alpha:  # LAS has no alpha dimension: an extra one keeps it
        np.testing.assert_array_equal(las["alpha"], channels["alpha"])


@pytest.mark.parametrize("alpha", [False, True])
def test_separate_eight_bit_colours_are_packed_for_pcd_as_pcl_does(tmp_path, alpha):
    points, channels = _points(), _eight_bit(alpha=alpha)
    hsurf.write(tmp_path / "c.pcd", points, attributes=channels, encoding="ascii")
    name = "rgba" if alpha else "rgb"
    header = (tmp_path / "c.pcd").read_text().split("DATA")[0]
    assert f"FIELDS x y z {name}\n" in header and "red" not in header
    _, got = hsurf.read(tmp_path / "c.pcd")
    assert got[name].dtype == np.float32
    np.testing.assert_array_equal(got[name].view(np.uint32), _packed(channels).view(np.uint32))
    # From LAS too: 16-bit channels that hold 8-bit colours.
    hsurf.write(tmp_path / "c.las", points, attributes=channels)
    _, las = hsurf.read(tmp_path / "c.las")
    hsurf.write(tmp_path / "l.pcd", points, attributes=las)
    _, again = hsurf.read(tmp_path / "l.pcd")
    assert set(again) & {"red", "green", "blue", "alpha"} == set()
    np.testing.assert_array_equal(again[name].view(np.uint32), _packed(channels).view(np.uint32))


def test_true_16_bit_colours_are_never_cut_to_8_bits(tmp_path):
    points = _points()
    gen = np.random.default_rng(3)
    channels = {name: gen.integers(0, 65536, N).astype(np.uint16)
                for name in ("red", "green", "blue")}
    channels["blue"][0] = 1  # not a multiple of 257
    for suffix in (".ply", ".pcd", ".las"):
        hsurf.write(tmp_path / f"c{suffix}", points, attributes=channels)
        _, got = hsurf.read(tmp_path / f"c{suffix}")
        assert "rgb" not in got, suffix
        for name, values in channels.items():
            assert got[name].dtype == np.uint16, (suffix, name)
            np.testing.assert_array_equal(got[name], values, err_msg=f"{suffix} {name}")


def test_float_colours_and_mixed_types_are_left_as_they_are(tmp_path):
    points = _points()
    gen = np.random.default_rng(4)
    unit = {name: gen.random(N).astype(np.float32) for name in ("red", "green", "blue")}
    mixed = {**_eight_bit(), "blue": gen.integers(0, 65536, N).astype(np.uint16)}
    for attributes in (unit, mixed):
        for fmt in ("PLY", "PCD", "LAS"):
            assert colours.for_format(fmt, attributes, N) is attributes, fmt
    hsurf.write(tmp_path / "u.ply", points, attributes=unit)
    _, got = hsurf.read(tmp_path / "u.ply")
    np.testing.assert_array_equal(got["red"], unit["red"])


def test_the_callers_attributes_are_not_modified(tmp_path):
    points, channels = _points(), _eight_bit()
    given = dict(channels)
    hsurf.write(tmp_path / "c.las", points, attributes=given)
    hsurf.write(tmp_path / "c.pcd", points, attributes=given)
    assert list(given) == ["red", "green", "blue"]
    for name, values in channels.items():
        assert given[name] is values and values.dtype == np.uint8


def test_packed_uint32_colours_and_formats_without_a_convention():
    channels = _eight_bit()
    packed = {"rgb": _packed(channels).view(np.uint32), "label": np.arange(N)}
    unpacked = colours.for_format("PLY", packed, N)
    assert list(unpacked) == ["red", "green", "blue", "label"]
    for name, values in channels.items():
        np.testing.assert_array_equal(unpacked[name], values)
    for fmt in ("text table", "NumPy", "raw float32 scan"):
        assert colours.for_format(fmt, packed, N) is packed
    both = {**channels, "rgb": packed["rgb"]}  # ambiguous: left for the writer as given
    assert colours.for_format("PCD", both, N) is both and colours.for_format("PLY", both, N) is both


def test_partial_or_mismatched_colours_are_left_for_the_writer_to_judge(tmp_path):
    """A packed colour beside any separate channel is left as it is (which one would win is
    not knowable); channels of the wrong length are not packed or stretched but reported by
    the writer under their own name."""
    channels = _eight_bit(alpha=True)
    rgba = _packed(channels)
    for beside in ({"alpha": channels["alpha"]}, {"red": channels["red"].astype(np.uint16)}):
        for given in ({"rgba": rgba, **beside}, {**beside, "rgba": rgba}):
            for fmt in ("PLY", "LAS", "PCD", "E57"):
                assert colours.for_format(fmt, given, N) is given, (fmt, list(given))
    short = {**_eight_bit(), "green": np.zeros(N - 1, np.uint8)}
    one = {**_eight_bit(), "green": np.zeros(1, np.uint8)}
    for given in (short, one):
        for suffix in (".pcd", ".las", ".ply"):
            with pytest.raises(hsurf.InputError, match="attribute 'green' must have 64 rows"):
                hsurf.write(tmp_path / f"c{suffix}", _points(), attributes=given)
    assert not list(tmp_path.iterdir())


def test_big_endian_channels_convert_like_native_ones():
    channels = {name: np.array([0, 257, 65535] * 2, ">u2") for name in ("red", "green", "blue")}
    reduced = colours.for_format("PLY", channels, 6)
    assert reduced["red"].dtype == np.uint8
    np.testing.assert_array_equal(reduced["red"], [0, 1, 255] * 2)
    packed = colours.for_format("PCD", channels, 6)
    np.testing.assert_array_equal(packed["rgb"].view(np.uint32), [0, 0x010101, 0xFFFFFF] * 2)
    swapped = {"rgb": packed["rgb"].astype(">f4")}
    back = colours.for_format("LAS", swapped, 6)
    np.testing.assert_array_equal(back["green"], [0, 257, 65535] * 2)


def test_real_las_colours_survive_ply_and_pcd(tmp_path):
    points, attributes = hsurf.read(shared_data("las", "simple.las"))
    assert attributes["red"].dtype == np.uint16
    for suffix in (".ply", ".pcd"):
        hsurf.write(tmp_path / f"s{suffix}", points, attributes=attributes)
        _, middle = hsurf.read(tmp_path / f"s{suffix}")
        hsurf.write(tmp_path / f"s{suffix}.las", points, attributes=middle)
        _, back = hsurf.read(tmp_path / f"s{suffix}.las")
        for name in ("red", "green", "blue"):
            np.testing.assert_array_equal(back[name], attributes[name], err_msg=f"{suffix} {name}")
