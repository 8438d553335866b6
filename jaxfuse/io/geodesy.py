"""WGS-84 geodesy: geodetic <-> ECEF <-> local ENU, vectorised numpy.

Closed-form or fixed-iteration formulas (no dependency): geodetic -> ECEF is exact;
ECEF -> geodetic uses Bowring's method with a fixed number of iterations, which converges
to well below a micrometre for any point from the Earth's centre region outward to orbit
altitudes (the tests check round trips to 1e-6 m). All functions broadcast over leading
axes and compute in float64: one ULP of float32 is metres at ECEF magnitudes.

Angles are degrees at the API (as logs store them), heights metres above the ellipsoid.
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  # semi-minor axis, m
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared

_BOWRING_ITERATIONS = 4


def geodetic_to_ecef(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """Geodetic latitude, longitude (degrees) and ellipsoidal height (m) to ECEF.

    Args:
      lat_deg: ``[...]`` latitude, degrees.
      lon_deg: ``[...]`` longitude, degrees.
      alt_m: ``[...]`` height above the WGS-84 ellipsoid, m.

    Returns:
      ``[..., 3]`` ECEF x, y, z in metres (float64).
    """
    lat = np.radians(np.asarray(lat_deg, np.float64))
    lon = np.radians(np.asarray(lon_deg, np.float64))
    alt = np.asarray(alt_m, np.float64)
    sin_lat = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)  # prime-vertical radius
    r = (n + alt) * np.cos(lat)
    return np.stack(
        [r * np.cos(lon), r * np.sin(lon), (n * (1.0 - WGS84_E2) + alt) * sin_lat], axis=-1
    )


def ecef_to_geodetic(ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF to geodetic latitude, longitude (degrees) and ellipsoidal height (m).

    Args:
      ecef: ``[..., 3]`` ECEF metres.

    Returns:
      ``(lat_deg, lon_deg, alt_m)``, each ``[...]`` float64.
    """
    ecef = np.asarray(ecef, np.float64)
    x, y, z = ecef[..., 0], ecef[..., 1], ecef[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    # Bowring: iterate on the reduced latitude beta; its first guess is already within
    # ~1e-3 arc-seconds near the surface, and each iteration gains several digits.
    beta = np.arctan2(z * WGS84_A, p * WGS84_B)
    for _ in range(_BOWRING_ITERATIONS):
        lat = np.arctan2(
            z + WGS84_EP2 * WGS84_B * np.sin(beta) ** 3,
            p - WGS84_E2 * WGS84_A * np.cos(beta) ** 3,
        )
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    # This height formula is well conditioned at every latitude, poles included
    # (p / cos(lat) - n is not).
    alt = p * cos_lat + z * sin_lat - WGS84_A**2 / n
    return np.degrees(lat), np.degrees(lon), alt


def ecef_to_enu_rotation(lat0_deg, lon0_deg) -> np.ndarray:
    """Rotation taking ECEF vectors into the local ENU frame at (lat0, lon0).

    Args:
      lat0_deg: latitude of the origin, degrees (scalar).
      lon0_deg: longitude of the origin, degrees (scalar).

    Returns:
      ``[3, 3]`` matrix whose rows are the east, north and up unit vectors in ECEF.
    """
    lat, lon = np.radians(float(lat0_deg)), np.radians(float(lon0_deg))
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array(
        [
            [-so, co, 0.0],
            [-sl * co, -sl * so, cl],
            [cl * co, cl * so, sl],
        ]
    )


def ecef_to_enu(ecef, lat0_deg, lon0_deg, alt0_m) -> np.ndarray:
    """ECEF positions to local ENU metres around a geodetic origin.

    Args:
      ecef: ``[..., 3]`` ECEF metres.
      lat0_deg, lon0_deg, alt0_m: the origin (degrees, degrees, m).

    Returns:
      ``[..., 3]`` east, north, up in metres (float64).
    """
    origin = geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)
    rot = ecef_to_enu_rotation(lat0_deg, lon0_deg)
    return (np.asarray(ecef, np.float64) - origin) @ rot.T


def enu_to_ecef(enu, lat0_deg, lon0_deg, alt0_m) -> np.ndarray:
    """Local ENU metres around a geodetic origin back to ECEF (inverse of ecef_to_enu).

    Args:
      enu: ``[..., 3]`` east, north, up in metres.
      lat0_deg, lon0_deg, alt0_m: the origin (degrees, degrees, m).

    Returns:
      ``[..., 3]`` ECEF metres (float64).
    """
    origin = geodetic_to_ecef(lat0_deg, lon0_deg, alt0_m)
    rot = ecef_to_enu_rotation(lat0_deg, lon0_deg)
    return np.asarray(enu, np.float64) @ rot + origin


def geodetic_to_enu(lat_deg, lon_deg, alt_m, lat0_deg, lon0_deg, alt0_m) -> np.ndarray:
    """Geodetic points to local ENU metres around a geodetic origin.

    Returns:
      ``[..., 3]`` east, north, up in metres (float64).
    """
    return ecef_to_enu(geodetic_to_ecef(lat_deg, lon_deg, alt_m), lat0_deg, lon0_deg, alt0_m)


def enu_to_geodetic(enu, lat0_deg, lon0_deg, alt0_m):
    """Local ENU metres around a geodetic origin to (lat_deg, lon_deg, alt_m)."""
    return ecef_to_geodetic(enu_to_ecef(enu, lat0_deg, lon0_deg, alt0_m))


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternions (w, x, y, z) to rotation matrices (normalised first).

    Args:
      q: ``[..., 4]`` quaternions, scalar first.

    Returns:
      ``[..., 3, 3]`` rotation matrices R with ``v_out = R @ v_in``.
    """
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )
