"""Readers and writers of real and exported logs, producing :mod:`jaxfuse.schema` drives."""

from jaxfuse.io.comma2k19 import (
    Comma2k19Info,
    RealDrive,
    read_comma2k19_route,
    read_comma2k19_segment,
)
from jaxfuse.io.geodesy import (
    ecef_to_enu,
    ecef_to_geodetic,
    enu_to_ecef,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)
from jaxfuse.io.logformat import LogDrive, LogInfo, LogMeta, read_drive, read_log, write_drive
from jaxfuse.io.resample import estimate_latency

__all__ = [
    "Comma2k19Info",
    "LogDrive",
    "LogInfo",
    "LogMeta",
    "RealDrive",
    "ecef_to_enu",
    "ecef_to_geodetic",
    "enu_to_ecef",
    "enu_to_geodetic",
    "estimate_latency",
    "geodetic_to_ecef",
    "geodetic_to_enu",
    "read_comma2k19_route",
    "read_comma2k19_segment",
    "read_drive",
    "read_log",
    "write_drive",
]
