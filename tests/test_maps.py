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


# Scale mode, every value worked by hand with p = (255 - v) / 255 and the default thresholds
# (0.65, 0.196; their gap 0.454), ratio = (p - 0.196) / 0.454:
#   v =   0: p = 1         -> occupied                          (all rules)
#   v =  89: p = 0.650980  -> occupied (>= 0.65)                (all rules)
#   v =  90: p = 0.647059, ratio = 0.993521 -> 100r = 99.35 -> 99;  1 + 98r = 98.36 -> 98
#   v = 100: p = 0.607843, ratio = 0.907143 -> 100r = 90.71 -> 91;  1 + 98r = 89.90 -> 89
#   v = 128: p = 0.498039, ratio = 0.665284 -> 100r = 66.53 -> 67;  1 + 98r = 66.20 -> 66
#   v = 200: p = 0.215686, ratio = 0.043362 -> 100r =  4.34 ->  4;  1 + 98r =  5.25 ->  5
#   v = 205: p = 0.196078, ratio = 0.000173 -> 100r =  0.02 ->  0;  1 + 98r =  1.02 ->  1
#   v = 254: p = 0.003922  -> free                              (all rules)
SCALE_PIXELS = np.array([[0, 89, 90, 100],
                         [128, 200, 205, 254]], dtype=np.uint8)
SCALE_NAV2 = [[67, 4, 0, 0], [100, 100, 99, 91]]  # grid row 0 = the image's bottom row
SCALE_ROS1 = [[66, 5, 1, 0], [100, 100, 98, 89]]


@pytest.mark.parametrize(("rule", "expected"), [(None, SCALE_NAV2), ("nav2", SCALE_NAV2),
                                                ("nav2-jazzy", SCALE_NAV2), ("ros1", SCALE_ROS1)])
def test_scale_mode_hand_computed(tmp_path, rule, expected):
    meta = {"mode": "scale"} | ({} if rule is None else {"tagloc_pixel_rule": rule})
    m = load_map(_write(tmp_path, SCALE_PIXELS, **meta))
    assert m.grid.tolist() == expected
    # AMCL's view: only exactly 0 is free and only exactly 100 is occupied
    assert m.occupied.sum() == 2


def test_pixel_rule_argument_overrides_yaml_and_unknown_rule_is_refused(tmp_path):
    path = _write(tmp_path, SCALE_PIXELS, mode="scale", tagloc_pixel_rule="ros1")
    assert load_map(path).grid.tolist() == SCALE_ROS1
    assert load_map(path, pixel_rule="nav2").grid.tolist() == SCALE_NAV2
    with pytest.raises(MapError, match=r"m\.yaml.*tagloc_pixel_rule 'nav3' unknown"):
        load_map(_write(tmp_path, SCALE_PIXELS, tagloc_pixel_rule="nav3"))


def test_thresholds_inclusive_in_nav2_strict_in_jazzy_and_ros1(tmp_path):
    # occupied_thresh 1 and free_thresh 0 are met exactly by black (p = 1) and white (p = 0)
    px = np.array([[0, 255, 128]], dtype=np.uint8)
    path = _write(tmp_path, px, occupied_thresh=1.0, free_thresh=0.0)
    assert load_map(path).grid.tolist() == [[100, 0, -1]]
    assert load_map(path, "nav2-jazzy").grid.tolist() == [[-1, -1, -1]]
    assert load_map(path, "ros1").grid.tolist() == [[-1, -1, -1]]
    # scale: ratio = p. 128 -> p = 0.498039: 100r = 49.80 -> 50 (nav2); 1 + 98r = 49.81 -> 49
    # (ROS1). Strict thresholds leave black and white in between: ROS1 gives 1 + 98 = 99 and 1.
    path = _write(tmp_path, px, occupied_thresh=1.0, free_thresh=0.0, mode="scale")
    assert load_map(path).grid.tolist() == [[100, 0, 50]]
    assert load_map(path, "ros1").grid.tolist() == [[99, 1, 49]]


@pytest.mark.parametrize("rule", ["nav2", "nav2-jazzy", "ros1"])
def test_every_grey_level_trinary(tmp_path, rule):
    # p = (255 - v) / 255 <= 0.196 <=> v >= 205.02; p >= 0.65 <=> v <= 89.25: no grey level sits
    # on a default threshold, so the three rules agree (the sample maps load as before)
    px = np.arange(256, dtype=np.uint8).reshape(1, 256)
    row = load_map(_write(tmp_path, px, tagloc_pixel_rule=rule)).grid[0]
    assert np.flatnonzero(row == 100).tolist() == list(range(0, 90))
    assert np.flatnonzero(row == 0).tolist() == list(range(206, 256))
    assert np.all(row[90:206] == -1)


def _rgba(values):
    """One image row of (grey, alpha) pairs as an RGBA array (OpenCV order BGRA)."""
    px = np.zeros((1, len(values), 4), dtype=np.uint8)
    for i, (v, a) in enumerate(values):
        px[0, i] = (v, v, v, a)
    return px


# opaque 205, 254 at alpha 128, black fully transparent, opaque black, opaque 254
RGBA = [(205, 255), (254, 128), (0, 0), (0, 255), (254, 255)]


@pytest.mark.parametrize("mode", ["trinary", "scale", "raw"])
@pytest.mark.parametrize("negate", [False, True])
def test_nav2_grey_8_bit_shortcut_equals_the_quanta_rule(mode, negate):
    """An 8-bit grey image in nav2's rule skips the 16-bit quanta (its own grey level): the grid
    equals the general path's for every grey level, mode and negate, with a PGM maxval of 255."""
    from tagloc_cli import maps

    rng = np.random.default_rng(4)
    img = np.concatenate([np.arange(256, dtype=np.uint8), rng.integers(0, 256, 44, dtype=np.uint8)]).reshape(20, 15)
    kw = dict(mode=mode, negate=negate, occupied_thresh=0.65, free_thresh=0.196)
    q, alpha = maps._quanta(img, None)
    want = np.ascontiguousarray(maps._nav2(q, alpha, mode, negate, 0.65, 0.196)[::-1])
    for maxval in (None, 255):
        got = maps.pixels_to_grid(img, rule="nav2", maxval=maxval, **kw)
        assert got.dtype == np.int8 and np.array_equal(got, want), (mode, negate, maxval)
    assert len(np.unique(want)) >= (3 if mode == "trinary" else 10)


def test_rgba_trinary_nav2_makes_every_pixel_not_opaque_unknown(tmp_path):
    m = load_map(_write(tmp_path, _rgba(RGBA), name="a.png"))
    assert m.grid.tolist() == [[-1, -1, -1, 100, 0]]


@pytest.mark.parametrize("rule", ["nav2-jazzy", "ros1"])
def test_rgba_trinary_jazzy_and_ros1_average_alpha_in(tmp_path, rule):
    # mean of (v, v, v, alpha) / 255; p = 1 - mean:
    #   (205, 255): mean 217.5  -> p = 0.147 < 0.196 free (unknown without alpha)
    #   (254, 128): mean 222.5  -> p = 0.127 free
    #   (0, 0):     mean 0      -> p = 1     occupied
    #   (0, 255):   mean 63.75  -> p = 0.75  occupied
    #   (254, 255): mean 254.25 -> p = 0.003 free
    m = load_map(_write(tmp_path, _rgba(RGBA), name="a.png", tagloc_pixel_rule=rule))
    assert m.grid.tolist() == [[0, 0, 100, 100, 0]]


def test_rgba_scale_mode_transparency(tmp_path):
    px = _rgba([(255, 255), (255, 0), (100, 254), (0, 0)])
    path = _write(tmp_path, px, name="a.png", mode="scale")
    # nav2 (both): any alpha below 255 is unknown; 100 opaque would be 91
    assert load_map(path).grid.tolist() == [[0, -1, -1, -1]]
    assert load_map(path, "nav2-jazzy").grid.tolist() == [[0, -1, -1, -1]]
    # ROS1: alpha only counts for in-between values, and only when fully transparent:
    # 100 at alpha 254 is 1 + 98 * 0.907143 = 89.9 -> 89; black at alpha 0 is still occupied
    assert load_map(path, "ros1").grid.tolist() == [[0, 0, 89, 100]]


def test_colour_pixel_is_grey_by_luma_in_nav2_by_channel_mean_before(tmp_path):
    # pure green: nav2's grey is GraphicsMagick's intensity 601/1024 * 255 = 149.7 -> 149,
    # p = 106 / 255 = 0.416: unknown. Channel mean 85 -> p = 0.667 > 0.65: occupied.
    px = np.zeros((1, 1, 3), dtype=np.uint8)
    px[0, 0] = (0, 255, 0)
    path = _write(tmp_path, px, name="c.png")
    assert load_map(path).grid.tolist() == [[-1]]
    assert load_map(path, "nav2-jazzy").grid.tolist() == [[100]]
    assert load_map(path, "ros1").grid.tolist() == [[100]]


# 16-bit samples: 0; 52691 (205 * 257 + 6); 52685 (205 * 257); 65278 (254 * 257); 25956
# (100 * 257 + 256). nav2 keeps 8 bits (quantum / 257, truncated): 0, 205, 205, 254, 100.
# nav2-jazzy keeps all 16: p = 1 - v / 65535 = 1, 0.195987 (< 0.196: free), 0.196078, 0.003922,
# 0.603937. ROS1 keeps the high byte (v >> 8): 0, 205, 205, 254, 101.
PX16 = np.array([[0, 52691, 52685, 65278, 25956]], dtype=np.uint16)


@pytest.mark.parametrize("suffix", ["pgm", "png"])
def test_16_bit_maps_trinary(tmp_path, suffix):
    path = _write(tmp_path, PX16, name=f"w.{suffix}")
    assert load_map(path).grid.tolist() == [[100, -1, -1, 0, -1]]
    assert load_map(path, "nav2-jazzy").grid.tolist() == [[100, 0, -1, 0, -1]]
    assert load_map(path, "ros1").grid.tolist() == [[100, -1, -1, 0, -1]]


@pytest.mark.parametrize("suffix", ["pgm", "png"])
def test_16_bit_maps_scale(tmp_path, suffix):
    path = _write(tmp_path, PX16, name=f"w.{suffix}", mode="scale")
    # 25956: nav2 grey 100 -> 91; jazzy ratio (0.603937 - 0.196) / 0.454 = 0.898539 -> 90;
    # ROS1 101 -> p = 0.603922, ratio 0.898507 -> 1 + 88.05 -> 89. 52691 / 52685 as 205 -> 0 / 1.
    assert load_map(path).grid.tolist() == [[100, 0, 0, 0, 91]]
    assert load_map(path, "nav2-jazzy").grid.tolist() == [[100, 0, 0, 0, 90]]
    assert load_map(path, "ros1").grid.tolist() == [[100, 1, 1, 0, 89]]


def test_pgm_with_maxval_100_is_scaled_to_full_range(tmp_path):
    # maxval 100: GraphicsMagick scales v to 65535 * v / 100 (rounded): 0 -> 0 (occupied),
    # 50 -> 32768 -> grey 127 (p = 0.502, unknown), 100 -> white (free), 20 -> 13107 -> grey 51
    # (p = 0.8, occupied). OpenCV alone returns 0, 50, 100, 20 unscaled.
    (tmp_path / "h.pgm").write_bytes(b"P5\n# made by hand\n4 1\n100\n" + bytes([0, 50, 100, 20]))
    doc = {"image": "h.pgm", "resolution": 0.5, "origin": [0.0, 0.0, 0.0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196}
    (tmp_path / "h.yaml").write_text(yaml.safe_dump(doc))
    assert load_map(tmp_path / "h.yaml").grid.tolist() == [[100, -1, 0, 100]]
    assert load_map(tmp_path / "h.yaml", "nav2-jazzy").grid.tolist() == [[100, -1, 0, 100]]


def test_raw_mode(tmp_path):
    px = np.array([[0, 50, 100, 101, 200, 255]], dtype=np.uint8)
    path = _write(tmp_path, px, mode="raw")
    assert load_map(path).grid.tolist() == [[0, 50, 100, -1, -1, -1]]
    assert load_map(path, "nav2-jazzy").grid.tolist() == [[0, 50, 100, -1, -1, -1]]
    # ROS1 stores the byte as it is: 101 stays, 200 and 255 wrap to int8 -56 and -1
    assert load_map(path, "ros1").grid.tolist() == [[0, 50, 100, 101, -56, -1]]
    # negate: nav2 ignores it in raw mode, ROS1 stores 255 - v
    path = _write(tmp_path, px, mode="raw", negate=1)
    assert load_map(path).grid.tolist() == [[0, 50, 100, -1, -1, -1]]
    assert load_map(path, "ros1").grid.tolist() == [[-1, -51, -101, -102, 55, 0]]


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


def test_unrotated_to_grid_gives_world_to_grids_cells():
    """The unrotated shortcut: world_to_grid's values for finite points (== : a zero's sign
    may differ), still non-finite for non-finite ones; in place into its input; refused on a
    rotated map (whose cells it would get wrong)."""
    g = np.zeros((30, 40), dtype=np.int8)
    m = OccupancyMap(grid=g, resolution_m=0.05, origin=np.array([-1.3, 2.1, 0.0]))
    assert m.unrotated
    rng = np.random.default_rng(3)
    xy = rng.uniform(-3, 4, (200, 2))
    xy[:5] = [[-1.3, 2.1], [-0.0, 0.0], [np.nan, 1.0], [1.0, np.inf], [-np.inf, -np.inf]]
    with np.errstate(invalid="ignore"):
        want = m.world_to_grid(xy)
    got = m.unrotated_to_grid(xy)
    ok = np.isfinite(want).all(axis=1)
    assert ok.sum() == 197
    np.testing.assert_array_equal(got[ok], want[ok])
    assert not np.isfinite(got[~ok]).all(axis=1).any()
    np.testing.assert_array_equal(np.floor(got[ok]), m.world_to_cell(xy[ok]))
    rows = xy.T.copy()  # a (2, N) block converted in place through its (N, 2) view
    assert m.unrotated_to_grid(rows.T, out=rows.T) is not None
    np.testing.assert_array_equal(rows.T, got)
    turned = OccupancyMap(grid=g, resolution_m=0.05, origin=np.array([-1.3, 2.1, 0.2]))
    assert not turned.unrotated
    with pytest.raises(ValueError, match="rotated"):
        turned.unrotated_to_grid(xy)


@pytest.mark.parametrize("resolution", [0.05, 1e-300])
def test_far_or_non_finite_points_are_off_the_grid_silently(resolution):
    """A route at 1e308 m, a start on a map of 1e-300 m cells: cells outside the grid, and no
    numpy warning printed beside the caller's one-line error."""
    import warnings

    m = OccupancyMap(np.zeros((4, 6), np.int8), resolution, np.array([-1.0, 2.0, 0.3]))
    far = np.array([[1e308, 0.0], [-1e308, 5.0], [np.inf, 0.0], [0.0, -np.inf], [np.nan, 0.0],
                    [0.0, 2.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cells = m.world_to_cell(far)
    assert cells.dtype == np.int64
    inside = m.in_bounds(cells)
    assert not inside[:5].any()
    if resolution == 0.05:  # an ordinary point keeps its ordinary cell
        assert cells[5].tolist() == np.floor(m.world_to_grid(far[5])).astype(int).tolist()
