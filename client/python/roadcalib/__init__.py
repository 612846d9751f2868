"""roadcalib: Python client of the roadcalib calibration service.

The generated stubs live in ``roadcalib.v1`` (``calibration_pb2``, ``calibration_pb2_grpc``);
``roadcalib.Client`` is a small typed wrapper over them.
"""

from roadcalib.client import Client, Location, RpcError, STATUS_NAMES

__all__ = ["Client", "Location", "RpcError", "STATUS_NAMES"]
