"""WGS-84 geodesy against published reference values and round trips."""

import numpy as np
import pytest

from jaxfuse.io import geodesy

# Reference values shared by pymap3d's and MATLAB's test suites (origin 42 N, 82 W, 200 m).
LLA0 = (42.0, -82.0, 200.0)
ECEF0 = (660675.2518247, -4700948.68316, 4245737.66222)
ECEF1 = (660930.192761082, -4701424.222957011, 4246579.604632881)
ENU1 = (186.27752, 286.84222, 939.69262)
VEC_ECEF = (5.0, 3.0, 2.0)
VEC_ENU = (5.368859646588048, 3.008520763668120, -0.352347711524077)


def test_geodetic_to_ecef_matches_reference_point():
    np.testing.assert_allclose(geodesy.geodetic_to_ecef(*LLA0), ECEF0, atol=1e-6)


def test_ecef_to_geodetic_matches_reference_point():
    lat, lon, alt = geodesy.ecef_to_geodetic(ECEF0)
    np.testing.assert_allclose([lat, lon], LLA0[:2], atol=1e-11)
    np.testing.assert_allclose(alt, LLA0[2], atol=1e-6)


def test_ecef_to_enu_matches_reference_point():
    np.testing.assert_allclose(geodesy.ecef_to_enu(ECEF1, *LLA0), ENU1, atol=1e-4)


def test_enu_rotation_matches_reference_vector():
    rot = geodesy.ecef_to_enu_rotation(*LLA0[:2])
    np.testing.assert_allclose(rot @ np.array(VEC_ECEF), VEC_ENU, atol=1e-12)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-15)


@pytest.mark.parametrize(
    ("lla", "ecef"),
    [
        ((0.0, 0.0, 0.0), (geodesy.WGS84_A, 0.0, 0.0)),
        ((0.0, 90.0, -1.0), (0.0, geodesy.WGS84_A - 1.0, 0.0)),
        ((90.0, 0.0, 0.0), (0.0, 0.0, geodesy.WGS84_B)),
        ((-90.0, 0.0, 10.0), (0.0, 0.0, -geodesy.WGS84_B - 10.0)),
    ],
)
def test_special_points(lla, ecef):
    np.testing.assert_allclose(geodesy.geodetic_to_ecef(*lla), ecef, atol=1e-6)
    lat, _, alt = geodesy.ecef_to_geodetic(ecef)
    assert lat == pytest.approx(lla[0], abs=1e-12)
    assert alt == pytest.approx(lla[2], abs=1e-6)


def test_geodetic_round_trip_is_micrometre_exact():
    rng = np.random.default_rng(0)
    lat = rng.uniform(-90.0, 90.0, 1000)
    lon = rng.uniform(-180.0, 180.0, 1000)
    alt = rng.uniform(-1000.0, 100e3, 1000)
    ecef = geodesy.geodetic_to_ecef(lat, lon, alt)
    back = geodesy.geodetic_to_ecef(*geodesy.ecef_to_geodetic(ecef))
    np.testing.assert_allclose(back, ecef, rtol=0, atol=1e-6)


def test_enu_round_trip_and_local_axes():
    rng = np.random.default_rng(1)
    enu = rng.uniform(-5e3, 5e3, (100, 3))
    lla = geodesy.enu_to_geodetic(enu, 37.7, -122.5, 30.0)
    np.testing.assert_allclose(geodesy.geodetic_to_enu(*lla, 37.7, -122.5, 30.0), enu, atol=1e-6)
    # 100 m straight up is (0, 0, 100); 1e-5 degrees north is about 1.11 m north.
    np.testing.assert_allclose(
        geodesy.geodetic_to_enu(37.7, -122.5, 130.0, 37.7, -122.5, 30.0), [0, 0, 100], atol=1e-6
    )
    north = geodesy.geodetic_to_enu(37.70001, -122.5, 30.0, 37.7, -122.5, 30.0)
    assert north[1] == pytest.approx(1.1099, abs=1e-3) and abs(north[0]) < 1e-9


def test_quaternion_to_matrix_rotates_and_normalises():
    half = np.sqrt(0.5)
    rot = geodesy.quaternion_to_matrix([2 * half, 0.0, 0.0, 2 * half])  # 90 deg about z
    np.testing.assert_allclose(rot @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    q = np.random.default_rng(2).normal(size=(10, 4))
    rots = geodesy.quaternion_to_matrix(q)
    np.testing.assert_allclose(
        rots @ np.swapaxes(rots, -1, -2), np.broadcast_to(np.eye(3), (10, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
