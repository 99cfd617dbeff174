"""WGS84 Universal Transverse Mercator, forward and inverse (Krueger series to n^3).

The series are those of Karney (2011), "Transverse Mercator with an accuracy of a few
nanometres", truncated at third order in the third flattening n: better than a millimetre
within a UTM zone, which is far below the drone data's own accuracy.
"""

from __future__ import annotations

import numpy as np

A_WGS84 = 6378137.0
F_WGS84 = 1.0 / 298.257223563
K0 = 0.9996
FALSE_EASTING = 500000.0
FALSE_NORTHING_SOUTH = 10000000.0

_N = F_WGS84 / (2.0 - F_WGS84)
_A = A_WGS84 / (1.0 + _N) * (1.0 + _N**2 / 4.0 + _N**4 / 64.0)
_ALPHA = (_N / 2 - 2 * _N**2 / 3 + 5 * _N**3 / 16, 13 * _N**2 / 48 - 3 * _N**3 / 5, 61 * _N**3 / 240)
_BETA = (_N / 2 - 2 * _N**2 / 3 + 37 * _N**3 / 96, _N**2 / 48 + _N**3 / 15, 17 * _N**3 / 480)
_DELTA = (2 * _N - 2 * _N**2 / 3 - 2 * _N**3, 7 * _N**2 / 3 - 8 * _N**3 / 5, 56 * _N**3 / 15)
_E = 2.0 * np.sqrt(_N) / (1.0 + _N)  # first eccentricity


def zone_of(lon_deg: float) -> int:
    """The standard UTM zone number (1..60) of a longitude (Norway/Svalbard exceptions ignored)."""
    return int(np.floor((float(lon_deg) + 180.0) / 6.0)) % 60 + 1


def central_meridian(zone: int) -> float:
    """Longitude in degrees of a zone's central meridian."""
    return 6.0 * zone - 183.0


def latlon_to_utm(
    lat_deg: np.ndarray | float, lon_deg: np.ndarray | float, zone: int, north: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Latitudes/longitudes (degrees, any shape) -> UTM easting, northing (metres) in ``zone``."""
    phi = np.radians(np.asarray(lat_deg, np.float64))
    lam = np.radians(np.asarray(lon_deg, np.float64) - central_meridian(zone))
    s = np.sin(phi)
    t = np.sinh(np.arctanh(s) - _E * np.arctanh(_E * s))
    xi_p = np.arctan2(t, np.cos(lam))
    eta_p = np.arctanh(np.sin(lam) / np.sqrt(1.0 + t * t))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(_ALPHA, start=1):
        xi = xi + a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta = eta + a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    easting = FALSE_EASTING + K0 * _A * eta
    northing = K0 * _A * xi + (0.0 if north else FALSE_NORTHING_SOUTH)
    return easting, northing


def utm_to_latlon(
    easting: np.ndarray | float, northing: np.ndarray | float, zone: int, north: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`latlon_to_utm`: UTM metres -> latitude, longitude in degrees."""
    xi = (np.asarray(northing, np.float64) - (0.0 if north else FALSE_NORTHING_SOUTH)) / (K0 * _A)
    eta = (np.asarray(easting, np.float64) - FALSE_EASTING) / (K0 * _A)
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(_BETA, start=1):
        xi_p = xi_p - b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p = eta_p - b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    chi = np.arcsin(np.sin(xi_p) / np.cosh(eta_p))
    phi = chi.copy()
    for j, d in enumerate(_DELTA, start=1):
        phi = phi + d * np.sin(2 * j * chi)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    return np.degrees(phi), np.degrees(lam) + central_meridian(zone)
