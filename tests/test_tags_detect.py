"""Detection: official corner order and pixel convention, backends, options."""

import sys

import numpy as np
import pytest

from tagloc_cli.errors import ParamError
from tagloc_cli.tags import apriltag_lib
from tagloc_cli.tags.detect import as_gray, make_detector
from tagloc_cli.tags.detection import Detection, quad_center
from tagrender import TagSpec, default_K, look_at_tag, render

K = default_K(640, 480)


def _one(dets: list[Detection], tag_id: int) -> Detection:
    found = [d for d in dets if d.id == tag_id]
    assert len(found) == 1, [d.id for d in dets]
    return found[0]


def test_upright_tag_p0_is_bottom_left_and_matches_truth():
    img, truth = render(640, 480, K, [TagSpec(5, 0.2, look_at_tag(1.5, yaw_rad=0.3))])
    det = _one(make_detector("tag36h11", "opencv").detect(img), 5)
    c = det.corners_px
    # Screen: p0 bottom-left (small x, large y), p1 bottom-right, p2 top-right, p3 top-left.
    assert c[0, 0] < c[1, 0] and c[0, 1] > c[3, 1]
    assert c[1, 1] > c[2, 1] and c[2, 0] > c[3, 0]
    # Counter-clockwise on screen (y down): negative shoelace area.
    area = 0.5 * sum(c[i, 0] * c[(i + 1) % 4, 1] - c[(i + 1) % 4, 0] * c[i, 1] for i in range(4))
    assert area < 0
    np.testing.assert_allclose(c, truth[5], atol=0.5)
    np.testing.assert_allclose(det.center_px, quad_center(truth[5]), atol=0.5)
    assert det.family == "tag36h11" and det.hamming == -1 and np.isnan(det.decision_margin)


def test_corner_zero_follows_the_tag_when_it_is_rolled():
    # The tag turned by 90° in its own plane (roll about z, into the tag): p0, the tag's
    # (-1, +1) corner, is now at another screen position; the detector must follow the tag.
    T = look_at_tag(1.2, roll_rad=np.pi / 2)
    img, truth = render(640, 480, K, [TagSpec(11, 0.2, T)])
    det = _one(make_detector(backend="opencv").detect(img), 11)
    np.testing.assert_allclose(det.corners_px, truth[11], atol=0.5)
    # (-1, +1) rotated by +90° about z (x right, y down) lands top-left on screen.
    assert det.corners_px[0, 0] < det.center_px[0] and det.corners_px[0, 1] < det.center_px[1]


@pytest.mark.parametrize("refinement", ["none", "subpix", "contour"])
def test_other_refinements_are_shifted_to_the_official_pixel_convention(refinement):
    T = look_at_tag(1.0, yaw_rad=0.4, pitch_rad=-0.2)
    img, truth = render(640, 480, K, [TagSpec(3, 0.2, T)])
    det = _one(make_detector(backend="opencv", corner_refinement=refinement).detect(img), 3)
    err = det.corners_px - truth[3]
    # Without the +0.5 shift these refinements read about 0.5 px low in x and y.
    assert abs(err.mean()) < 0.3
    assert np.abs(err).max() < 1.5


@pytest.mark.parametrize("backend", ["apriltag", "opencv"])
def test_several_tags_sorted_by_id_and_nothing_in_an_empty_image(backend):
    specs = [TagSpec(9, 0.16, look_at_tag(1.6, offset_xy_m=(-0.35, 0.0))),
             TagSpec(2, 0.16, look_at_tag(2.0, yaw_rad=-0.5, offset_xy_m=(0.4, 0.1)))]
    img, truth = render(640, 480, K, specs)
    dets = make_detector(backend=backend).detect(img)
    assert [d.id for d in dets] == [2, 9]
    for d in dets:
        np.testing.assert_allclose(d.corners_px, truth[d.id], atol=0.6)
    assert make_detector(backend=backend).detect(np.full((120, 160), 128, np.uint8)) == []


def test_bgr_input_is_converted_and_bad_arrays_refused():
    img, _ = render(320, 240, default_K(320, 240, 250), [TagSpec(1, 0.2, look_at_tag(1.0))])
    bgr = np.repeat(img[:, :, None], 3, axis=2)
    assert [d.id for d in make_detector().detect(bgr)] == [1]
    with pytest.raises(ParamError, match="8-bit"):
        as_gray(img.astype(np.float32))
    with pytest.raises(ParamError, match="shape"):
        as_gray(np.zeros((4, 4, 2), np.uint8))


def test_bad_options_give_one_line_param_errors():
    with pytest.raises(ParamError, match="unknown tag family"):
        make_detector("tag99h1")
    with pytest.raises(ParamError, match="backend"):
        make_detector(backend="magic")
    with pytest.raises(ParamError, match="corner_refinement"):
        make_detector(backend="opencv", corner_refinement="best")
    with pytest.raises(ParamError, match="no_such_field"):
        make_detector(backend="opencv", no_such_field=3)
    # snake_case names reach OpenCV's DetectorParameters.
    d = make_detector(backend="opencv", min_marker_perimeter_rate=0.01)
    assert d.params.minMarkerPerimeterRate == pytest.approx(0.01)  # type: ignore[attr-defined]


def test_missing_pupil_apriltags_is_a_clear_param_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pupil_apriltags", None)  # import now raises ImportError
    monkeypatch.setattr(apriltag_lib, "_APRILTAG_CACHE", {})
    with pytest.raises(ParamError, match=r"pupil-apriltags.*--detector opencv"):
        make_detector(backend="apriltag")


def test_quad_center_is_the_diagonal_intersection():
    sq = np.array([[0.0, 10.0], [10.0, 10.0], [10.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(quad_center(sq), [5.0, 5.0])
    # A perspective-distorted quad: the centre is not the mean of the corners.
    q = np.array([[0.0, 10.0], [20.0, 12.0], [18.0, 0.0], [0.0, 2.0]])
    c = quad_center(q)
    for a, b in ((0, 2), (1, 3)):
        d = q[b] - q[a]
        v = c - q[a]
        assert abs(d[0] * v[1] - d[1] * v[0]) < 1e-9  # c lies on both diagonals


def test_both_backends_agree_on_ids_and_corner_order():
    pytest.importorskip("pupil_apriltags")
    specs = [TagSpec(0, 0.2, look_at_tag(1.4, yaw_rad=0.5, roll_rad=0.3, offset_xy_m=(-0.3, 0))),
             TagSpec(17, 0.2, look_at_tag(1.8, yaw_rad=-0.4, roll_rad=2.5, offset_xy_m=(0.4, 0)))]
    img, truth = render(640, 480, K, specs)
    a = make_detector(backend="opencv").detect(img)
    b = make_detector(backend="apriltag").detect(img)
    assert [d.id for d in a] == [d.id for d in b] == [0, 17]
    for da, db in zip(a, b, strict=True):
        np.testing.assert_allclose(da.corners_px, db.corners_px, atol=0.5)
        np.testing.assert_allclose(db.corners_px, truth[db.id], atol=0.5)
        assert db.hamming == 0 and db.decision_margin > 20
    # One official-library detector per configuration for the whole process.
    assert make_detector(backend="apriltag")._detector is make_detector(backend="apriltag")._detector  # type: ignore[attr-defined]
    with pytest.raises(ParamError, match="tag36h10"):
        make_detector("tag36h10", backend="apriltag")


def test_the_official_library_is_the_default_backend():
    img, truth = render(640, 480, K, [TagSpec(5, 0.2, look_at_tag(1.5, yaw_rad=0.3))])
    d = make_detector()
    assert d.backend == "apriltag"
    det = _one(d.detect(img), 5)
    # The official library reports a decision margin and a Hamming distance; OpenCV neither.
    assert det.hamming == 0 and det.decision_margin > 20
    np.testing.assert_allclose(det.corners_px, truth[5], atol=0.5)
    assert d.settings() == {"backend": "apriltag", "family": "tag36h11", "min_decision_margin": 0.0,
                            "quad_decimate": 1.0, "quad_sigma": 0.0, "refine_edges": True,
                            "decode_sharpening": 0.25, "nthreads": 1}


def test_min_decision_margin_drops_weak_detections_after_detection():
    img, _ = render(640, 480, K, [TagSpec(5, 0.2, look_at_tag(1.5, yaw_rad=0.3))])
    margin = _one(make_detector().detect(img), 5).decision_margin
    assert [d.id for d in make_detector(min_decision_margin=margin - 1).detect(img)] == [5]
    assert make_detector(min_decision_margin=margin + 1).detect(img) == []
    # OpenCV reports no margin (nan): a minimum keeps its detections.
    assert [d.id for d in make_detector(backend="opencv", min_decision_margin=1e6).detect(img)] == [5]
    with pytest.raises(ParamError, match="min_decision_margin"):
        make_detector(min_decision_margin=-1)


def test_official_options_reach_the_library_and_bad_values_are_named():
    d = make_detector(quad_decimate=2.0, refine_edges=False, decode_sharpening=0.5, nthreads=2)
    lib = d._detector.tag_detector_ptr.contents  # type: ignore[attr-defined]
    assert lib.quad_decimate == pytest.approx(2.0) and lib.refine_edges == 0
    assert lib.decode_sharpening == pytest.approx(0.5) and lib.nthreads == 2
    for kwargs, needle in (({"quad_decimate": 0.5}, "quad_decimate"),
                           ({"decode_sharpening": -1.0}, "decode_sharpening"),
                           ({"nthreads": 0}, "nthreads"), ({"nthreads": 1.5}, "nthreads"),
                           ({"corner_refinement": "none"}, "corner_refinement")):
        with pytest.raises(ParamError, match=needle):
            make_detector(**kwargs)


def test_family_sizes_are_the_dictionaries_sizes() -> None:
    """The tag map's id range per family is the number of codes the detector knows."""
    from tagloc_cli.tags.families import FAMILIES, FAMILY_SIZES, dictionary

    assert set(FAMILY_SIZES) == set(FAMILIES)
    for family, n in FAMILY_SIZES.items():
        assert dictionary(family).bytesList.shape[0] == n, family
