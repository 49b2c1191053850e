"""map_server maps: pixel rules per mode, the origin rule, distance field, bad input."""

import cv2
import numpy as np
import pytest
import yaml

from tagloc_cli.errors import MapError
from tagloc_cli.maps import OccupancyMap, load_map, save_map


def _write(tmp_path, pixels, name="m.pgm", **meta):
    cv2.imwrite(str(tmp_path / name), pixels)
    doc = {"image": name, "resolution": 0.5, "origin": [0.0, 0.0, 0.0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196}
    doc.update(meta)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


# image row 0 is the top; values chosen to hit each rule of map_server
PIXELS = np.array([[0, 254, 205],
                   [100, 128, 255]], dtype=np.uint8)


def test_trinary_rules_and_row_flip(tmp_path):
    m = load_map(_write(tmp_path, PIXELS))
    # grid row 0 is the image's bottom row
    # p = (255 - v) / 255: 100 -> 0.608 unknown; 128 -> 0.498 unknown; 255 -> 0 free
    assert m.grid.tolist() == [[-1, -1, 0], [100, 0, -1]]
    assert m.occupied.tolist() == [[False, False, False], [True, False, False]]
    assert m.free.tolist() == [[False, False, True], [False, True, False]]


def test_map_saver_unknown_205_is_unknown_but_free_with_looser_threshold(tmp_path):
    px = np.array([[205]], dtype=np.uint8)
    assert load_map(_write(tmp_path, px)).grid.tolist() == [[-1]]
    assert load_map(_write(tmp_path, px, free_thresh=0.25)).grid.tolist() == [[0]]


def test_negate(tmp_path):
    m = load_map(_write(tmp_path, PIXELS, negate=1))
    # p = v / 255: 0 -> free, 254 -> occupied, 205 -> 0.804 occupied; 100 -> 0.39 unknown,
    # 128 -> 0.50 unknown, 255 -> occupied
    assert m.grid.tolist() == [[-1, -1, 100], [0, 100, 100]]


def test_scale_mode(tmp_path):
    m = load_map(_write(tmp_path, PIXELS, mode="scale"))

    def scaled(v):
        p = (255 - v) / 255
        return int(np.rint(99 * (p - 0.196) / (0.65 - 0.196)))

    # image bottom row [100, 128, 255] -> grid row 0; top row [0, 254, 205] -> grid row 1.
    # 205 gives p = 0.19608, just above free_thresh: scaled to 0.
    assert m.grid.tolist() == [[scaled(100), scaled(128), 0], [100, 0, scaled(205)]]
    assert scaled(205) == 0 and 0 < scaled(128) < scaled(100) < 100
    # AMCL's view: only exactly 0 is free and only exactly 100 is occupied
    assert m.free.sum() == 3 and m.occupied.sum() == 1


def test_scale_mode_transparent_is_unknown(tmp_path):
    rgba = np.zeros((1, 2, 4), dtype=np.uint8)
    rgba[..., :3] = 255
    rgba[0, 0, 3] = 255
    rgba[0, 1, 3] = 0
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), rgba)
    m = load_map(_write(tmp_path, rgba, name="a.png", mode="scale"))
    assert m.grid.tolist() == [[0, -1]]


def test_raw_mode(tmp_path):
    px = np.array([[0, 50, 100, 101, 255]], dtype=np.uint8)
    m = load_map(_write(tmp_path, px, mode="raw"))
    assert m.grid.tolist() == [[0, 50, 100, -1, -1]]


def test_origin_and_cell_conversion_without_yaw():
    m = OccupancyMap(np.zeros((4, 6), np.int8), 0.5, np.array([-1.0, 2.0, 0.0]))
    np.testing.assert_allclose(m.cell_to_world([0, 0]), [-0.75, 2.25])
    np.testing.assert_array_equal(m.world_to_cell([[-0.75, 2.25], [1.9, 3.9]]), [[0, 0], [5, 3]])
    assert m.in_bounds(m.world_to_cell([[2.01, 2.1]])).tolist() == [False]


def test_origin_yaw_rotates_grid_about_lower_left_corner(tmp_path):
    px = np.full((2, 4), 254, np.uint8)
    m = load_map(_write(tmp_path, px, resolution=1.0, origin=[1.0, 1.0, np.pi / 2]))
    # cell (col 0, row 0) centre is at grid (0.5, 0.5) -> rotated 90 deg about (1, 1)
    np.testing.assert_allclose(m.cell_to_world([0, 0]), [0.5, 1.5], atol=1e-12)
    np.testing.assert_allclose(m.cell_to_world([3, 0]), [0.5, 4.5], atol=1e-12)
    np.testing.assert_array_equal(m.world_to_cell([[0.5, 4.5], [0.1, 1.1]]), [[3, 0], [0, 0]])
    rng = np.random.default_rng(1)
    cells = np.stack([rng.integers(0, 4, 20), rng.integers(0, 2, 20)], axis=-1)
    np.testing.assert_array_equal(m.world_to_cell(m.cell_to_world(cells)), cells)


def test_distance_field_metres_capped_and_cached():
    g = np.zeros((5, 9), np.int8)
    g[2, 0] = 100
    m = OccupancyMap(g, 0.1)
    d = m.distance_field_m(0.5)
    assert d[2, 0] == 0.0
    assert np.isclose(d[2, 3], 0.3, atol=1e-5)
    assert np.isclose(d[0, 0], 0.2, atol=1e-5)
    assert d[2, 8] == pytest.approx(0.5)  # 0.8 m capped at 0.5
    assert m.distance_field_m(0.5) is d
    assert m.distance_at([[10.0, 10.0]], 0.5).tolist() == [0.5]
    empty = OccupancyMap(np.zeros((2, 2), np.int8), 0.1)
    assert np.all(empty.distance_field_m(2.0) == 2.0)


def test_save_and_load_round_trip(tmp_path):
    g = np.array([[0, 100, -1], [0, 0, 100]], np.int8)
    m = OccupancyMap(g, 0.05, np.array([1.5, -2.0, 0.1]))
    save_map(m, tmp_path / "out.yaml")
    back = load_map(tmp_path / "out.yaml")
    np.testing.assert_array_equal(back.grid, g)
    np.testing.assert_allclose(back.origin, m.origin)
    assert back.resolution_m == 0.05


def test_free_cells_world():
    g = np.full((3, 3), 100, np.int8)
    g[1, 2] = 0
    m = OccupancyMap(g, 1.0)
    np.testing.assert_allclose(m.free_cells_world(), [[2.5, 1.5]])


@pytest.mark.parametrize(
    ("meta", "pattern"),
    [
        ({"resolution": None}, "resolution"),
        ({"origin": [0, 0]}, "origin"),
        ({"occupied_thresh": 1.5}, "occupied_thresh"),
        ({"free_thresh": -0.1}, "free_thresh"),
        ({"free_thresh": 0.7}, "free_thresh"),
        ({"mode": "fancy"}, "mode"),
        ({"image": "nope.pgm"}, "nope.pgm"),
    ],
)
def test_bad_yaml_values(tmp_path, meta, pattern):
    with pytest.raises(MapError, match=pattern):
        load_map(_write(tmp_path, PIXELS, **meta))


def test_missing_keys_and_files(tmp_path):
    (tmp_path / "k.yaml").write_text("resolution: 0.05\n")
    with pytest.raises(MapError, match=r"missing key\(s\) \['image', 'origin'\]"):
        load_map(tmp_path / "k.yaml")
    with pytest.raises(MapError, match="does not exist"):
        load_map(tmp_path / "none.yaml")
    (tmp_path / "bad.pgm").write_bytes(b"not an image")
    (tmp_path / "b.yaml").write_text("image: bad.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(MapError, match="could not be read"):
        load_map(tmp_path / "b.yaml")
