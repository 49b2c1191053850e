import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tagloc_cli import geometry as g

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
angle = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
se2 = st.tuples(finite, finite, angle).map(lambda t: np.array(t))
quat = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1)


def _yaw_close(a, b, tol=1e-9):
    return np.all(np.abs(g.wrap_angle(np.asarray(a) - np.asarray(b))) < tol)


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_in_half_open_interval(a):
    w = g.wrap_angle(a)
    assert -np.pi < w <= np.pi
    assert np.isclose(np.cos(w), np.cos(a), atol=1e-6) and np.isclose(np.sin(w), np.sin(a), atol=1e-6)


def test_wrap_angle_edges():
    assert g.wrap_angle(np.pi) == np.pi
    assert g.wrap_angle(-np.pi) == np.pi
    assert g.wrap_angle(3 * np.pi) == np.pi
    np.testing.assert_allclose(g.wrap_angle([0.0, 2 * np.pi, -0.5]), [0.0, 0.0, -0.5], atol=1e-12)


def test_wrap_scalar_has_the_bits_of_wrap_angle():
    # both branches of wrap_angle (|a| < 3 pi and beyond), the edges, the non-finite values
    rng = np.random.default_rng(3)
    a = np.r_[rng.uniform(-12, 12, 3000), rng.uniform(-1e6, 1e6, 500), rng.normal(0, 1e-12, 50),
              [np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 0.0, -0.0, 1e300, np.nan, np.inf, -np.inf],
              np.nextafter(np.pi, 0.0), np.nextafter(-np.pi, 0.0), np.nextafter(3 * np.pi, 10.0)]
    got = np.array([g.wrap_scalar(float(v)) for v in a])
    with np.errstate(invalid="ignore"):  # (fmod of an infinity)
        want = np.array([float(g.wrap_angle(v)) for v in a])
    assert got.tobytes() == want.tobytes()
    assert type(g.wrap_scalar(1.0)) is float


@given(se2)
def test_se2_compose_inverse_is_identity(a):
    ident = g.se2_compose(a, g.se2_inverse(a))
    np.testing.assert_allclose(ident[:2], [0.0, 0.0], atol=1e-9)
    assert _yaw_close(ident[2], 0.0)
    ident2 = g.se2_compose(g.se2_inverse(a), a)
    np.testing.assert_allclose(ident2[:2], [0.0, 0.0], atol=1e-9)


@given(se2, se2)
def test_se2_ominus_undoes_oplus(a, b):
    back = g.se2_ominus(g.se2_oplus(a, b), b)
    np.testing.assert_allclose(back[:2], a[:2], atol=1e-8)
    assert _yaw_close(back[2], a[2], 1e-9)


@given(se2, se2)
def test_se2_between_recovers_increment(a, b):
    d = g.se2_between(a, b)
    c = g.se2_compose(a, d)
    np.testing.assert_allclose(c[:2], b[:2], atol=1e-8)
    assert _yaw_close(c[2], b[2])


def test_se2_vectorized_matches_loop():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3))
    b = rng.normal(size=(50, 3))
    vec = g.se2_compose(a, b)
    loop = np.array([g.se2_compose(x, y) for x, y in zip(a, b, strict=True)])
    np.testing.assert_allclose(vec, loop)
    # broadcasting one pose against many
    np.testing.assert_allclose(g.se2_compose(a[0], b), np.array([g.se2_compose(a[0], y) for y in b]))


def test_se2_known_values():
    a = np.array([1.0, 2.0, np.pi / 2])
    b = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(g.se2_compose(a, b), [1.0, 3.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(g.se2_transform_points(a, [[1.0, 0.0]]), [[1.0, 3.0]], atol=1e-12)


@given(quat)
def test_quat_matrix_round_trip(q):
    q = q / np.linalg.norm(q)
    r = g.quat_to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(r), 1.0)
    q2 = g.matrix_to_quat(r)
    # q and -q are the same rotation
    assert np.isclose(abs(np.dot(q, q2)), 1.0, atol=1e-9)


@given(angle)
def test_yaw_quat_round_trip(y):
    assert _yaw_close(g.yaw_from_quat(g.quat_from_yaw(y)), y)
    assert _yaw_close(g.yaw_from_matrix(g.quat_to_matrix(g.quat_from_yaw(y))), y)


def test_optical_rotation_matches_rpy():
    q = g.quat_from_rpy(-np.pi / 2, 0.0, -np.pi / 2)
    np.testing.assert_allclose(q, g.OPTICAL_FROM_BODY_QUAT_XYZW, atol=1e-12)
    r = g.quat_to_matrix(q)
    # optical z (forward) is body x; optical x (right) is body -y; optical y (down) is body -z
    np.testing.assert_allclose(r[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(r[:, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)


@given(arrays(np.float64, 3, elements=finite), quat, arrays(np.float64, 3, elements=finite), quat)
def test_se3_inverse_and_ominus(t1, q1, t2, q2):
    a = g.se3_from_tq(t1, q1)
    b = g.se3_from_tq(t2, q2)
    np.testing.assert_allclose(g.se3_compose(a, g.se3_inverse(a)), np.eye(4), atol=1e-8)
    np.testing.assert_allclose(g.se3_ominus(g.se3_oplus(a, b), b), a, atol=1e-8)
    t, q = g.se3_to_tq(a)
    np.testing.assert_allclose(g.se3_from_tq(t, q), a, atol=1e-9)


@given(se2, se2)
def test_se3_planar_agrees_with_se2(a, b):
    m = g.se3_compose(g.se3_from_se2(a), g.se3_from_se2(b))
    c = g.se3_to_se2(m)
    d = g.se2_compose(a, b)
    np.testing.assert_allclose(c[:2], d[:2], atol=1e-8)
    assert _yaw_close(c[2], d[2], 1e-9)


def test_slerp_endpoints_and_midpoint():
    q0 = g.quat_from_yaw(0.0)
    q1 = g.quat_from_yaw(1.0)
    np.testing.assert_allclose(g.quat_slerp(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(g.quat_slerp(q0, q1, 1.0), q1, atol=1e-12)
    assert np.isclose(g.yaw_from_quat(g.quat_slerp(q0, q1, 0.25)), 0.25)
    # shortest arc across ±π
    qa, qb = g.quat_from_yaw(3.0), g.quat_from_yaw(-3.0)
    mid = g.yaw_from_quat(g.quat_slerp(qa, qb, 0.5))
    assert _yaw_close(mid, np.pi, 1e-9)


def test_rotation_angle():
    assert np.isclose(g.rotation_angle(g.quat_to_matrix(g.quat_from_yaw(0.3))), 0.3)


def test_se2_interpolate_linear_xy_shortest_arc_yaw():
    p0 = np.array([0.0, 0.0, 3.0])
    p1 = np.array([2.0, -4.0, -3.0])
    np.testing.assert_allclose(g.se2_interpolate(p0, p1, 0.0), p0)
    np.testing.assert_allclose(g.se2_interpolate(p0, p1, 1.0)[:2], p1[:2])
    mid = g.se2_interpolate(p0, p1, 0.5)
    np.testing.assert_allclose(mid[:2], [1.0, -2.0])
    assert _yaw_close(mid[2], np.pi, 1e-9)  # across ±π, not through 0
    many = g.se2_interpolate(np.stack([p0, p0]), np.stack([p1, p1]), np.array([0.25, 0.75]))
    assert many.shape == (2, 3)
    np.testing.assert_allclose(many[0, :2], [0.5, -1.0])
