"""roadcalib: Python client of the roadcalib calibration service.

The generated stubs live in ``roadcalib.v1`` (``calibration_pb2``, ``calibration_pb2_grpc``);
``roadcalib.Client`` is a small typed wrapper over them.
"""

from roadcalib.client import (
    PROJECTION_STATUS_NAMES,
    STATUS_NAMES,
    ArrayResult,
    Client,
    Location,
    Locations,
    Projection,
    Projections,
    RpcError,
    VersionMismatchError,
    Versions,
)

__all__ = [
    "ArrayResult",
    "Client",
    "Location",
    "Locations",
    "PROJECTION_STATUS_NAMES",
    "Projection",
    "Projections",
    "RpcError",
    "STATUS_NAMES",
    "VersionMismatchError",
    "Versions",
]
