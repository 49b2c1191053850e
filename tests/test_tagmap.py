import numpy as np
import pytest

from tagloc_cli import geometry as geo
from tagloc_cli.errors import TagMapError
from tagloc_cli.tagmap import TagMap, TagPose, load_tagmap, save_tagmap, wall_tag_orientation
from tagloc_cli.tags.families import official_tag_image


def test_round_trip_keeps_extra_fields(tmp_path):
    tm = TagMap(default_size_m=0.2)
    q = wall_tag_orientation(np.pi / 2)
    tm.tags[4] = TagPose(4, 0.25, np.array([1.0, 2.0, 0.5]), q, {"sightings": 7})
    tm.tags[1] = TagPose(1, 0.2, np.array([0.0, -1.0, 0.4]), q)
    path = tmp_path / "tags.yaml"
    save_tagmap(tm, path)
    back = load_tagmap(path)
    assert back.ids() == [1, 4]
    assert back.tags[4].extra == {"sightings": 7}
    assert back.size_of(4) == 0.25 and back.size_of(99) == 0.2
    np.testing.assert_allclose(back.tags[4].T_map_tag, tm.tags[4].T_map_tag, atol=1e-8)


def test_wall_tag_frame_convention():
    # wall surface faces +y (normal yaw 90 deg): tag z (into the tag) is -y, y (down) is -z,
    # x (right, for a viewer looking along -y) is -x.
    r = geo.quat_to_matrix(wall_tag_orientation(np.pi / 2))
    np.testing.assert_allclose(r[:, 2], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(r[:, 0], [-1, 0, 0], atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("tags: 3\n", "'tags'"),
        ("- 1\n", "mapping"),
        ("tags:\n  - {id: 1, position: [0, 0], orientation: [0, 0, 0, 1]}\n", "position"),
        ("tags:\n  - {id: 1, position: [0, 0, 0]}\n", "orientation"),
        ("tags:\n  - {id: 1, position: [0, 0, 0], orientation: [0, 0, 0, 2]}\n", "unit"),
        ("tags:\n  - {id: x, position: [0, 0, 0], orientation: [0, 0, 0, 1]}\n", "integer"),
        ("family: tag99\ntags: []\n", "family"),
        ("default_size_m: -1\ntags: []\n", "positive"),
        ("tags:\n  - {id: 1, position: [0, 0, 0], orientation: [0, 0, 0, 1]}\n"
         "  - {id: 1, position: [0, 0, 0], orientation: [0, 0, 0, 1]}\n", "twice"),
        ("tags: [\n", "not valid YAML"),
        # a typo in a top-level key would silently leave the default size in place
        ("tag_size_m: 0.16\ntags: []\n", "unknown key 'tag_size_m'; did you mean 'default_size_m'"),
        ("colour: red\ntags: []\n", r"unknown key 'colour' \(known"),
    ],
)
def test_malformed_tag_maps(tmp_path, text, pattern):
    path = tmp_path / "t.yaml"
    path.write_text(text)
    with pytest.raises(TagMapError, match=pattern):
        load_tagmap(path)


def test_missing_tag_map(tmp_path):
    with pytest.raises(TagMapError, match="does not exist"):
        load_tagmap(tmp_path / "none.yaml")


def test_official_image_is_opencv_bitmap_turned_180():
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    raw = cv2.aruco.generateImageMarker(d, 5, 80)
    off = official_tag_image("tag36h11", 5, 80)
    np.testing.assert_array_equal(off, raw[::-1, ::-1])
    assert off[0, 0] == 0 and off.shape == (80, 80)
