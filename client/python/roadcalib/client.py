"""A thin wrapper over the generated roadcalib.v1 stubs.

Every call carries a deadline and an ``x-request-id`` (the server logs it); gRPC errors surface as
``RpcError`` with the status code name, the server's message and that request id. Frames and units
follow the proto: pixels of the raw image ((0, 0) the centre of its top-left pixel, so that a
W x H image holds [-0.5, W - 0.5) x [-0.5, H - 0.5)); WGS84 degrees with heights in metres above
the WGS84 ellipsoid, not above sea level (a GNSS receiver's "altitude" is often above the geoid,
tens of metres apart: about 47 m in Munich); LiDAR-frame metres.

The locate wrappers split a large call into batches (the server refuses more than
``--max_pixels_per_request``, default 1,000,000, pixels or points per RPC). Their results carry the
mapper and georeference versions that answered (``result.versions``); if the site is recalibrated
between two batches of one call they raise ``VersionMismatchError`` instead of returning answers of
two calibrations (the API cannot pin a version, so the call is not retried: call again).
"""

from __future__ import annotations

import dataclasses
import numbers
import random
import re
import time
import uuid
from typing import Any, Iterable, Iterator, List, Optional, Sequence, Tuple

import grpc

try:  # numpy is optional: only the *_array methods need it
    import numpy as np
except ImportError:  # pragma: no cover
    np = None

from roadcalib.v1 import calibration_pb2 as pb
from roadcalib.v1 import calibration_pb2_grpc as pb_grpc

# LocationStatus codes (the int8 ``status`` of pixel_to_wgs84_array) -> names.
STATUS_NAMES = {
    pb.LOCATION_STATUS_OK: "ok",
    pb.LOCATION_STATUS_INVALID_PIXEL: "invalid_pixel",
    pb.LOCATION_STATUS_OUTSIDE_IMAGE: "outside_image",
    pb.LOCATION_STATUS_UNDISTORT_FAILED: "undistort_failed",
    pb.LOCATION_STATUS_ABOVE_HORIZON: "above_horizon",
    pb.LOCATION_STATUS_OFF_ROAD: "off_road",
}

# ProjectionStatus codes (the int8 ``status`` of wgs84_to_pixel_array) -> names.
PROJECTION_STATUS_NAMES = {
    pb.PROJECTION_STATUS_OK: "ok",
    pb.PROJECTION_STATUS_BEHIND_CAMERA: "behind_camera",
    pb.PROJECTION_STATUS_PAST_DISTORTION_RADIUS: "past_distortion_radius",
    pb.PROJECTION_STATUS_OUTSIDE_IMAGE: "outside_image",
    pb.PROJECTION_STATUS_BEYOND_HORIZON: "beyond_horizon",
}


def _bound(radius_m: float, not_estimated):
    # The wire's 0 means "not estimated" (learned mappers): a tracker must not read it as no error.
    return not_estimated if radius_m == 0 else radius_m


def _covariance(c: "pb.HorizontalCovariance") -> Tuple[Tuple[float, float], Tuple[float, float]]:
    return ((c.east_east_m2, c.east_north_m2), (c.east_north_m2, c.north_north_m2))


def _fill_from_locations(out, start: int, resp: "pb.PixelToWGS84Response") -> None:
    # pixel_to_wgs84_array's arrays from Location messages, from `start` on.
    for k, loc in enumerate(resp.locations):
        i = start + k
        out["status"][i] = loc.status
        if loc.status != pb.LOCATION_STATUS_OK:
            continue
        out["lat_deg"][i] = loc.wgs84.lat_deg
        out["lon_deg"][i] = loc.wgs84.lon_deg
        out["alt_m"][i] = loc.wgs84.alt_m
        out["xyz_lidar_m"][i] = (loc.point_lidar.x_m, loc.point_lidar.y_m, loc.point_lidar.z_m)
        out["range_m"][i] = loc.range_m
        out["extrapolated"][i] = loc.extrapolated
        out["horizontal_error_95_m"][i] = _bound(loc.horizontal_error_95_m, float("nan"))
        if loc.HasField("horizontal_covariance_enu"):
            out["horizontal_covariance_enu_m2"][i] = _covariance(loc.horizontal_covariance_enu)


class RpcError(Exception):
    """A failed call: ``code`` is the gRPC status code name (e.g. ``NOT_FOUND``), ``message`` the
    server's, ``request_id`` the call's ``x-request-id`` (the ``request_id`` of the server's log
    line for it; None when no call was made, e.g. ``wait_ready``). str() names all three.
    ``error_kind`` is what the server said beyond the code, the name of an ``ErrorKind``
    (``ERROR_KIND_SERVER_BUSY``: send again after a back-off; ``ERROR_KIND_REGISTRY_STORAGE``: its
    storage failed, the same call fails again until an operator mends it), or None. It is not a
    ``grpc.RpcError``: ``code`` is a string, not a method."""

    def __init__(
        self,
        code: str,
        message: str,
        request_id: Optional[str] = None,
        error_kind: Optional[str] = None,
    ):
        text = f"{code}: {message}"
        if request_id:
            text += f" (request_id {request_id})"
        super().__init__(text)
        self.code = code
        self.message = message
        self.request_id = request_id
        self.error_kind = error_kind


@dataclasses.dataclass(frozen=True)
class Versions:
    """The registry versions that answered a locate call (PixelToWGS84 / WGS84ToPixel): the
    camera's mapper (built from its intrinsics, extrinsics and its LiDAR's road model, as its
    metadata's ``derived_from`` says) and the LiDAR's georeference. Versions are immutable: the
    same pair gives the same answers."""

    mapper_version: int
    georeference_version: int

    def __str__(self) -> str:
        return f"mapper v{self.mapper_version}, georeference v{self.georeference_version}"


class VersionMismatchError(RpcError):
    """Two batches of one split call were answered by different mapper / georeference versions:
    the site was recalibrated during the call. Nothing is returned (the request cannot pin
    versions, so the client does not retry on its own): call again. ``code`` is ``ABORTED``;
    ``first`` and ``other`` are the two ``Versions``, ``first_request_id`` and ``request_id`` the
    batches' request ids."""

    def __init__(
        self,
        call: str,
        first: Versions,
        other: Versions,
        first_items: Tuple[int, int],
        other_items: Tuple[int, int],
        first_request_id: Optional[str],
        request_id: Optional[str],
    ):
        super().__init__(
            "ABORTED",
            f"{call}: the site was recalibrated during the call: items {first_items[0]}-"
            f"{first_items[1] - 1} were answered by {first} (request_id {first_request_id}), "
            f"items {other_items[0]}-{other_items[1] - 1} by {other}; nothing is returned, "
            "call again",
            request_id=request_id,
        )
        self.first = first
        self.other = other
        self.first_request_id = first_request_id


class _Answered:
    # What answered a locate call; None (and not stale) when no RPC was made (empty input).
    versions: Optional[Versions] = None
    mapper_stale: bool = False

    @property
    def mapper_version(self) -> Optional[int]:
        return None if self.versions is None else self.versions.mapper_version

    @property
    def georeference_version(self) -> Optional[int]:
        return None if self.versions is None else self.versions.georeference_version


class Locations(_Answered, list):
    """pixel_to_wgs84's list of Location, with ``versions`` (``Versions``: what answered every
    pixel; also ``mapper_version``, ``georeference_version``) and ``mapper_stale``."""


class Projection(tuple):
    """One wgs84_to_pixel answer: the tuple (status, u_px, v_px) (raw image, pixels; None unless
    status is "ok"), which unpacks as three, with the fields by name and ``depth_m``: metres along
    the camera's optical axis (camera-frame z) for every status, negative behind the camera."""

    def __new__(cls, status: str, u_px: Optional[float], v_px: Optional[float], depth_m: float):
        self = super().__new__(cls, (status, u_px, v_px))
        self.depth_m = depth_m
        return self

    def __getnewargs__(self):  # copy and pickle build it again through __new__
        return (self[0], self[1], self[2], self.depth_m)

    status = property(lambda self: self[0])
    u_px = property(lambda self: self[1])
    v_px = property(lambda self: self[2])

    def __repr__(self) -> str:
        return f"Projection({self[0]!r}, {self[1]!r}, {self[2]!r}, depth_m={self.depth_m!r})"


class Projections(_Answered, list):
    """wgs84_to_pixel's list of Projection, with ``versions`` and ``mapper_stale`` as
    ``Locations``."""


class ArrayResult(_Answered, dict):
    """The *_array methods' dict of numpy arrays, with ``versions`` and ``mapper_stale`` as
    attributes (not keys: every key is an array of length N)."""


def _as_sequence(items):
    """A list of what an iterator or generator yields; a sequence or array as it is (the calls
    take its length and slice it into batches)."""
    return items if hasattr(items, "__len__") and hasattr(items, "__getitem__") else list(items)


# The item a locate call's INVALID_ARGUMENT names first: "pixels[7].u_px: not finite".
_ITEM_INDEX = re.compile(r"\b(pixels|points|u_px|v_px|lat_deg|lon_deg|alt_m)\[(\d+)\]")


def _error_kind(e) -> Optional[str]:
    """The call's ``roadcalib-error-kind`` trailing metadata, None when it has none."""
    try:
        return dict(e.trailing_metadata() or ()).get("roadcalib-error-kind")
    except Exception:  # pragma: no cover - not a grpc.Call
        return None


def _seconds_ok(value) -> bool:
    # Also refuses NaN (every call would fail DEADLINE_EXCEEDED), None and bools.
    return (
        isinstance(value, numbers.Real) and not isinstance(value, bool) and 0 < value <= 86400
    )


class _Batches:
    """The version-consistency rule of one split call: every batch answered by one Versions."""

    def __init__(
        self, client: "Client", call: str, n: int, batch_size: int, timeout_s: Optional[float]
    ):
        if (
            isinstance(batch_size, bool)
            or not isinstance(batch_size, numbers.Integral)
            or batch_size < 1
        ):
            raise ValueError(f"batch_size: must be a whole number >= 1, got {batch_size!r}")
        if timeout_s is not None and not _seconds_ok(timeout_s):
            raise ValueError(f"timeout_s: must be None or in (0, 86400] seconds, not {timeout_s!r}")
        self._timeout_s = timeout_s
        self._end = None if timeout_s is None else time.monotonic() + timeout_s
        self._client = client
        self._call = call
        self._n = n
        self._size = int(batch_size)
        self._again = False
        self.versions: Optional[Versions] = None
        self.mapper_stale = False
        self._first: Tuple[Tuple[int, int], Optional[str]] = ((0, 0), None)
        client.last_mapper_stale = False

    def deadline_s(self, start: int) -> Optional[float]:
        """The deadline of the batch from ``start`` on: what is left of the call's timeout_s
        (None: the client's deadline_s for each batch); DEADLINE_EXCEEDED once none is left."""
        if self._end is None:
            return None
        left = self._end - time.monotonic()
        if left <= 0:
            raise self._timed_out(start, None)  # no call made: no request id
        return min(left, self._client.deadline_s)

    def _timed_out(self, start: int, request_id: Optional[str]) -> RpcError:
        return RpcError(
            "DEADLINE_EXCEEDED",
            f"{self._call}: timeout_s {self._timeout_s} s passed with {start} of {self._n} "
            "items answered",
            request_id,
        )

    def __iter__(self):
        """(start, stop) of each batch in turn; a batch send() split is sent again, smaller."""
        start = 0
        while start < self._n:
            stop = min(start + self._size, self._n)
            self._again = False
            yield start, stop
            if not self._again:
                start = stop

    def send(self, start: int, stop: int, call):
        """call()'s response, or None when the server refused the batch as too large
        (RESOURCE_EXHAUSTED: more items than its --max_pixels_per_request, an answer over its
        --max_message_mb): the batches are halved and this one is sent again, as the CLI does.
        An error that names an item of the batch (``pixels[7].u_px``) names it by its index in
        the caller's sequence instead (``pixels[10007].u_px``)."""
        try:
            return call()
        except RpcError as e:
            # The call's own budget ran out during this batch: said as the call's, with the count.
            if (
                e.code == "DEADLINE_EXCEEDED"
                and self._end is not None
                and time.monotonic() >= self._end - 0.001
            ):
                raise self._timed_out(start, e.request_id) from None
            if e.code == "RESOURCE_EXHAUSTED" and stop - start > 1:
                self._size = max(1, (stop - start) // 2)
                self._again = True
                return None
            if start == 0:
                raise
            shifted = _ITEM_INDEX.sub(lambda m: f"{m[1]}[{int(m[2]) + start}]", e.message, count=1)
            raise RpcError(e.code, shifted, e.request_id, e.error_kind) from None

    def answered(self, items: Tuple[int, int], resp) -> None:
        got = Versions(resp.mapper_version, resp.georeference_version)
        request_id = self._client.last_request_id
        if self.versions is None:
            self.versions, self._first = got, (items, request_id)
        elif got != self.versions:
            raise VersionMismatchError(
                self._call, self.versions, got, self._first[0], items, self._first[1], request_id
            )
        self.mapper_stale = self.mapper_stale or resp.mapper_stale
        self._client.last_mapper_stale = self.mapper_stale

    def result(self, out: _Answered):
        out.versions = self.versions
        out.mapper_stale = self.mapper_stale
        return out


def _channel_options(limit: int, options: Optional[Iterable[Tuple[str, Any]]]):
    # The caller's options win over the client's message size defaults (no duplicate keys).
    extra = []
    for item in options.items() if isinstance(options, dict) else (options or ()):
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
            raise ValueError(f"options: expected (name, value) pairs, got {item!r}")
        extra.append((item[0], item[1]))
    named = {k for k, _ in extra}
    defaults = [
        ("grpc.max_send_message_length", limit),
        ("grpc.max_receive_message_length", limit),
        # A dropped connection (a restart, a drained replica) is tried again within 0.1-1 s
        # rather than gRPC's 1-120 s, and the name resolution a failed connection waits for comes
        # within 0.1 s rather than 30 s, so that the reads' retries find the server once it is
        # back (client.cc says what was measured).
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
        ("grpc.dns_min_time_between_resolutions_ms", 100),
    ]
    return [o for o in defaults if o[0] not in named] + extra


@dataclasses.dataclass(frozen=True)
class Location:
    """One located pixel. Position fields are None unless ``status == "ok"``."""

    status: str
    lat_deg: Optional[float] = None
    lon_deg: Optional[float] = None
    alt_m: Optional[float] = None  # above the WGS84 ellipsoid, metres (not above sea level)
    x_lidar_m: Optional[float] = None
    y_lidar_m: Optional[float] = None
    z_lidar_m: Optional[float] = None
    range_m: Optional[float] = None  # distance from the LiDAR
    extrapolated: bool = False
    # 95% bound of the horizontal error, metres; None where not estimated (learned mappers), inf
    # where the ray grazes the surface
    horizontal_error_95_m: Optional[float] = None
    # The 2x2 covariance (m^2, rows and columns east, north) that bound is the 95% radius of, as
    # ((ee, en), (en, nn)); None where not estimated or not asked for (include_covariance). A
    # camera's positions share its extrinsics' error: they are correlated, not independent.
    horizontal_covariance_enu_m2: Optional[Tuple[Tuple[float, float], Tuple[float, float]]] = None


class Client:
    """Client of roadcalib.v1.CalibrationService at ``target`` (host:port)."""

    def __init__(
        self,
        target: str,
        deadline_s: float = 30.0,
        calibrate_deadline_s: float = 900.0,
        max_message_mb: int = 1024,
        token: Optional[str] = None,
        tls_ca_file: Optional[str] = None,
        tls_cert_file: Optional[str] = None,
        tls_key_file: Optional[str] = None,
        options: Optional[Sequence[Tuple[str, Any]]] = None,
        retry_unavailable_s: float = 5.0,
    ):
        """``deadline_s``: the deadline of each read RPC, seconds; a locate call split into
        batches gives each batch this long (pass ``timeout_s`` to a locate call to bound the whole
        call). ``calibrate_deadline_s``: that of calibration steps (``calibrate``, prune, purge).
        ``max_message_mb``: the largest message the channel sends or receives (the server has its
        own limit, --max_message_mb: a batch it refuses as too large is halved and sent again).

        ``tls_ca_file``: PEM roots of the server's certificate (TLS); ``tls_cert_file`` and
        ``tls_key_file``: this client's certificate (mTLS; ValueError without ``tls_ca_file``);
        ``token``: sent as
        ``authorization: Bearer <token>`` on every call.

        ``options``: gRPC channel arguments, (name, value) pairs (or a dict) passed to the
        channel constructor, e.g. ``[("grpc.initial_reconnect_backoff_ms", 200),
        ("grpc.max_reconnect_backoff_ms", 2000), ("grpc.keepalive_time_ms", 10000)]``. They win
        over the message size limits and reconnect backoff (0.1-1 s) the client sets.

        ``retry_unavailable_s``: reads (get_site, get_calibration, list_sites, list_versions,
        pixel_to_wgs84, wgs84_to_pixel and their raw forms) that meet UNAVAILABLE (a server
        restarting or busy, a replica draining; not the registry's own storage error,
        ERROR_KIND_REGISTRY_STORAGE) or the server's CANCELLED are sent again, about
        50 ms, 100 ms, ... (at most 1 s, jittered) apart, for up to this long from the first
        send within their deadline; 0: never. Writes are sent once."""
        if not (0 <= retry_unavailable_s <= 3600):
            raise ValueError("retry_unavailable_s: must be in 0..3600")
        for name, value in (("deadline_s", deadline_s), ("calibrate_deadline_s", calibrate_deadline_s)):
            if not _seconds_ok(value):
                raise ValueError(f"{name}: must be in (0, 86400] seconds, not {value!r}")
        if ":" not in target:
            raise ValueError(f"target: {target!r} has no port (host:port, e.g. '{target}:50051')")
        if token is not None:
            # A token read from a file written on Windows ends in "\r": sent as is, gRPC would
            # refuse the header. The server trims its own tokens file the same way.
            token = token.strip()
            bad = next((c for c in token if not 0x21 <= ord(c) <= 0x7E), None)
            if bad is not None:
                raise ValueError(
                    f"token: holds {bad!r}, not a printable ASCII character (it is sent as an "
                    "HTTP/2 header)"
                )
        self.retry_unavailable_s = retry_unavailable_s
        limit = max_message_mb * 1024 * 1024
        options = _channel_options(limit, options)
        if (tls_cert_file or tls_key_file) and not tls_ca_file:
            # Without a CA the channel would be plaintext, the certificate unused.
            raise ValueError(
                "tls_cert_file / tls_key_file: a client certificate needs tls_ca_file too"
            )
        if tls_ca_file:

            def read(path: Optional[str]) -> Optional[bytes]:
                if not path:
                    return None
                with open(path, "rb") as f:
                    return f.read()

            creds = grpc.ssl_channel_credentials(
                root_certificates=read(tls_ca_file),
                private_key=read(tls_key_file),
                certificate_chain=read(tls_cert_file),
            )
            self._channel = grpc.secure_channel(target, creds, options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._token = token
        self._closed = False
        self.stub = pb_grpc.CalibrationServiceStub(self._channel)
        self.deadline_s = deadline_s
        self.calibrate_deadline_s = calibrate_deadline_s
        self.last_mapper_stale = False
        # The x-request-id of the latest call made (None before the first).
        self.last_request_id: Optional[str] = None
        # Per client, like last_mapper_stale and last_request_id: share a Client across threads
        # only for calls that do not read them (results and errors carry their own).
        self.last_damaged_versions: List[pb.DamagedVersion] = []

    def close(self) -> None:
        self._closed = True
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Waits until the channel is connected; ``RpcError`` UNAVAILABLE after ``timeout_s``."""
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            raise RpcError("UNAVAILABLE", f"not connected within {timeout_s} s") from None

    def _metadata(self) -> Tuple[Tuple[str, str], ...]:
        md: Tuple[Tuple[str, str], ...] = (("x-request-id", "py" + uuid.uuid4().hex[:14]),)
        if self._token:
            md += (("authorization", "Bearer " + self._token),)
        return md

    def _call(self, method, request, deadline_s: Optional[float] = None, read: bool = False):
        if self._closed:  # gRPC's own ValueError would not be an RpcError
            raise RpcError("CANCELLED", "the client was closed")
        metadata = self._metadata()
        request_id = metadata[0][1]
        self.last_request_id = request_id
        start = time.monotonic()
        deadline = start + (deadline_s or self.deadline_s)
        backoff_s = 0.05
        try:
            while True:
                try:
                    return method(
                        request, timeout=max(0.0, deadline - time.monotonic()), metadata=metadata
                    )
                except grpc.RpcError as e:
                    now = time.monotonic()
                    if (
                        not read
                        # The client never cancels its calls: CANCELLED is the server's (a
                        # drain cut the call, or gRPC refused it at the server's SIGTERM).
                        or e.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED)
                        # The server is up and its registry's storage failed: the same call
                        # fails again until an operator mends the volume.
                        or _error_kind(e) == "ERROR_KIND_REGISTRY_STORAGE"
                        or now - start + backoff_s > self.retry_unavailable_s
                        # An attempt needs time to answer (else DEADLINE_EXCEEDED would replace
                        # what the server said).
                        or now + backoff_s + 0.05 >= deadline
                        # close() cancels the calls in flight: those are the caller's.
                        or self._closed
                    ):
                        raise
                # Jittered, so that clients refused together do not all come back together.
                time.sleep(backoff_s * random.uniform(0.5, 1.0))
                backoff_s = min(2 * backoff_s, 1.0)
                if self._closed:  # closed during the wait: the channel is gone
                    raise RpcError("CANCELLED", "the client was closed", request_id)
        except grpc.RpcError as e:  # grpc.Call carries code() and details()
            # The server echoes the id in its initial metadata (as it logged it); a call that
            # never reached it has none: the id sent is the one to look for.
            try:
                echoed = dict(e.initial_metadata() or ()).get("x-request-id")
                kind = dict(e.trailing_metadata() or ()).get("roadcalib-error-kind")
            except Exception:  # pragma: no cover - not a grpc.Call
                echoed = kind = None
            raise RpcError(e.code().name, e.details() or "", echoed or request_id, kind) from None

    # --- reads -------------------------------------------------------------------------------
    def get_site(self, site_id: str, verify_pixel_tables: bool = False) -> pb.GetSiteResponse:
        """The site's configuration and current artifacts. ``verify_pixel_tables`` also reads
        each current mapper's pixel table whole (tens of MB a camera) and checks its SHA-256: a
        missing or damaged one is in ``damaged_artifacts`` (error "pixel table: ...") and its
        mapper is reported stale."""
        return self._call(
            self.stub.GetSite,
            pb.GetSiteRequest(site_id=site_id, verify_pixel_tables=verify_pixel_tables),
            read=True,
        )

    def get_calibration(self, site_id: str, camera_id: str) -> pb.GetCalibrationResponse:
        """The camera's current intrinsics, extrinsics (with their cones), its LiDAR's
        georeference and road residual map, and the mapper's report."""
        return self._call(
            self.stub.GetCalibration,
            pb.GetCalibrationRequest(site_id=site_id, camera_id=camera_id),
            read=True,
        )

    def list_sites(self, page_size: int = 100) -> Iterator[pb.SiteSummary]:
        token = ""
        while True:
            resp = self._call(
                self.stub.ListSites,
                pb.ListSitesRequest(page_size=page_size, page_token=token),
                read=True,
            )
            yield from resp.sites
            token = resp.next_page_token
            if not token:
                return

    def delete_site(self, site_id: str, confirm_site_id: str) -> str:
        """Takes a site out of service (needs the ``admin`` scope); ``confirm_site_id`` repeats
        ``site_id``. Returns the entry under the registry's ``trash/`` that now holds its
        history."""
        return self._call(
            self.stub.DeleteSite,
            pb.DeleteSiteRequest(site_id=site_id, confirm_site_id=confirm_site_id),
        ).trash_name

    def list_versions(
        self, site_id: str, kind: int, sensor_id: str = ""
    ) -> List[pb.ArtifactMetadata]:
        """Every readable version, newest first. Versions whose files are damaged are left out of
        the list and kept in ``self.last_damaged_versions`` (``pb.DamagedVersion``: the version
        and the reason), so that an operator can still pick an intact one to restore."""
        out: List[pb.ArtifactMetadata] = []
        self.last_damaged_versions = []
        token = ""
        while True:
            resp = self._call(
                self.stub.ListVersions,
                pb.ListVersionsRequest(
                    site_id=site_id, kind=kind, sensor_id=sensor_id, page_token=token
                ),
                read=True,
            )
            out.extend(resp.versions)
            self.last_damaged_versions.extend(resp.damaged_versions)
            token = resp.next_page_token
            if not token:
                return out

    def restore_version(
        self, site_id: str, kind: int, sensor_id: str, version: int
    ) -> pb.ArtifactMetadata:
        """Makes ``version`` of an artifact current again (republished as the newest version,
        nothing deleted) and returns the new version's metadata; ``sensor_id`` is "" for
        ``pb.ARTIFACT_KIND_SITE``. Sent once (a write)."""
        return self._call(
            self.stub.RestoreVersion,
            pb.RestoreVersionRequest(
                site_id=site_id, kind=kind, sensor_id=sensor_id, version=version
            ),
        ).metadata

    def prune_site(
        self, site_id: str, keep_versions: int, dry_run: bool = False
    ) -> pb.PruneSiteResponse:
        """Retention (needs the ``admin`` scope): removes a site's old versions. Each artifact
        keeps its newest ``keep_versions`` (>= 1) intact versions, every version a kept one was
        derived from, and the pixel tables kept mappers name. ``dry_run``: report what would go,
        remove nothing."""
        if isinstance(keep_versions, bool) or not isinstance(keep_versions, numbers.Integral) or (
            keep_versions < 1
        ):
            raise ValueError(f"keep_versions: {keep_versions!r} is not an integer >= 1")
        return self._call(
            self.stub.PruneSite,
            pb.PruneSiteRequest(site_id=site_id, keep_versions=int(keep_versions), dry_run=dry_run),
            self.calibrate_deadline_s,
        )

    def list_trash(self) -> List[pb.TrashEntry]:
        """The deleted sites in the registry's trash, newest first (needs the ``admin`` scope)."""
        return list(self._call(self.stub.ListTrash, pb.ListTrashRequest(), read=True).entries)

    def undelete_site(self, trash_name: str) -> str:
        """Puts a deleted site back under its id (needs the ``admin`` scope) and returns the id.
        ``RpcError`` ALREADY_EXISTS when a site of that id was created since."""
        return self._call(
            self.stub.UndeleteSite, pb.UndeleteSiteRequest(trash_name=trash_name)
        ).site_id

    def purge_trash(self, min_age_days: float, dry_run: bool = False) -> pb.PurgeTrashResponse:
        """Removes deleted sites from the registry's trash once deleted ``min_age_days`` (> 0)
        ago or more, of the sites this client's token is given (needs the ``admin`` scope)."""
        if isinstance(min_age_days, bool) or not (
            isinstance(min_age_days, numbers.Real) and 0 < min_age_days <= 36500
        ):
            raise ValueError(f"min_age_days: {min_age_days!r} is not a number of days in (0, 36500]")
        return self._call(
            self.stub.PurgeTrash,
            pb.PurgeTrashRequest(min_age_days=float(min_age_days), dry_run=dry_run),
            self.calibrate_deadline_s,
        )

    # --- calibration steps (requests are the proto messages) ---------------------------------
    def put_site(
        self,
        site: pb.SiteConfig,
        expected_version: Optional[int] = None,
        keep_labels_and_mode: bool = False,
    ) -> pb.PutSiteResponse:
        """Publishes the site's configuration. ``expected_version``: only over that version (0: a
        new site), else RpcError ABORTED, for a read-modify-write of labels that must not undo
        another writer's change. ``keep_labels_and_mode``: labels not named (and paper_mode) keep
        their current values; a label set to "" is removed."""
        req = pb.PutSiteRequest(site=site, keep_labels_and_mode=keep_labels_and_mode)
        if expected_version is not None:
            req.expected_version = expected_version
        return self._call(self.stub.PutSite, req)

    def calibrate(self, method_name: str, request):
        """Runs a calibration RPC by name (e.g. "FitRoad") with the long deadline."""
        return self._call(getattr(self.stub, method_name), request, self.calibrate_deadline_s)

    # --- locate --------------------------------------------------------------------------------
    # The wrappers below split a call into batches of at most batch_size items (the server
    # refuses more than --max_pixels_per_request, default 1,000,000, per RPC). Every batch's
    # response names the mapper and georeference versions that answered it; a call whose batches
    # were answered by different ones raises VersionMismatchError (the requests cannot pin a
    # version) rather than return positions of two calibrations side by side.
    def pixel_to_wgs84_raw(
        self,
        site_id: str,
        camera_id: str,
        pixels: Iterable[Tuple[float, float]],
        include_covariance: bool = False,
        timeout_s: Optional[float] = None,
    ) -> pb.PixelToWGS84Response:
        """One PixelToWGS84 RPC, not split: the response carries ``mapper_version`` and
        ``georeference_version``. ``timeout_s``: its deadline (None: ``deadline_s``)."""
        req = pb.PixelToWGS84Request(
            site_id=site_id,
            camera_id=camera_id,
            include_horizontal_covariance=include_covariance,
        )
        for u, v in pixels:
            req.pixels.add(u_px=float(u), v_px=float(v))
        return self._call(self.stub.PixelToWGS84, req, timeout_s, read=True)

    def pixel_to_wgs84_columns_raw(
        self,
        site_id: str,
        camera_id: str,
        u_px: Iterable[float],
        v_px: Iterable[float],
        include_covariance: bool = False,
        timeout_s: Optional[float] = None,
    ) -> pb.PixelToWGS84Response:
        """One PixelToWGS84 RPC, not split, with the pixels as two arrays (numpy arrays or
        sequences of floats) and the answers in the response's ``columns``."""
        req = pb.PixelToWGS84Request(
            site_id=site_id,
            camera_id=camera_id,
            include_horizontal_covariance=include_covariance,
            columns=True,
        )
        req.u_px.extend(u_px)
        req.v_px.extend(v_px)
        return self._call(self.stub.PixelToWGS84, req, timeout_s, read=True)

    def wgs84_to_pixel_raw(
        self,
        site_id: str,
        camera_id: str,
        points: Iterable[Tuple[float, float, float]],
        timeout_s: Optional[float] = None,
    ) -> pb.WGS84ToPixelResponse:
        """One WGS84ToPixel RPC, not split: the response carries ``mapper_version`` and
        ``georeference_version``. ``timeout_s``: its deadline (None: ``deadline_s``)."""
        req = pb.WGS84ToPixelRequest(site_id=site_id, camera_id=camera_id)
        for lat, lon, alt in points:
            req.points.add(lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt))
        return self._call(self.stub.WGS84ToPixel, req, timeout_s, read=True)

    def wgs84_to_pixel_columns_raw(
        self,
        site_id: str,
        camera_id: str,
        lat_deg: Iterable[float],
        lon_deg: Iterable[float],
        alt_m: Iterable[float],
        timeout_s: Optional[float] = None,
    ) -> pb.WGS84ToPixelResponse:
        """One WGS84ToPixel RPC, not split, with the points as three arrays (numpy arrays or
        sequences of floats) and the answers in the response's ``columns``."""
        req = pb.WGS84ToPixelRequest(site_id=site_id, camera_id=camera_id, columns=True)
        req.lat_deg.extend(lat_deg)
        req.lon_deg.extend(lon_deg)
        req.alt_m.extend(alt_m)
        return self._call(self.stub.WGS84ToPixel, req, timeout_s, read=True)

    def pixel_to_wgs84(
        self,
        site_id: str,
        camera_id: str,
        pixels: Sequence[Tuple[float, float]],
        batch_size: int = 10000,
        include_covariance: bool = False,
        timeout_s: Optional[float] = None,
    ) -> Locations:
        """Locates raw pixels (u, v); one Location per pixel, in order.

        Sent in batches of ``batch_size`` pixels, halved while the server refuses one as too
        large (RESOURCE_EXHAUSTED: its --max_pixels_per_request or --max_message_mb; every
        wrapper below does so). ``include_covariance`` also asks for each
        position's ``horizontal_covariance_enu_m2`` (else None; it adds a third to a response).
        The returned list's ``versions`` (``Versions``) names the mapper and georeference
        versions that answered every pixel; if the site was recalibrated between two batches,
        ``VersionMismatchError`` (an ``RpcError``, ``ABORTED``) is raised instead and nothing is
        returned: call again. No RPC is made for no pixels (``versions`` None).
        ``mapper_stale`` (on the list, and ``self.last_mapper_stale``) tells whether an input the
        answering mapper was built from (intrinsics, extrinsics, road model) now has a newer
        version with other content. ``timeout_s`` bounds the whole call, every batch and retry
        (``RpcError`` DEADLINE_EXCEEDED saying how many were answered); None: each batch has
        the client's ``deadline_s``.
        """
        pixels = _as_sequence(pixels)
        batches = _Batches(self, "pixel_to_wgs84", len(pixels), batch_size, timeout_s)
        out = Locations()
        for start, stop in batches:
            resp = batches.send(
                start,
                stop,
                lambda: self.pixel_to_wgs84_raw(
                    site_id, camera_id, pixels[start:stop], include_covariance,
                    batches.deadline_s(start),
                ),
            )
            if resp is None:
                continue
            batches.answered((start, stop), resp)
            out.extend(self._locations(resp))
        return batches.result(out)

    def wgs84_to_pixel(
        self,
        site_id: str,
        camera_id: str,
        points: Sequence[Tuple[float, float, float]],
        batch_size: int = 10000,
        timeout_s: Optional[float] = None,
    ) -> Projections:
        """Projects (lat_deg, lon_deg, alt_m) points into the camera's raw image.

        One ``Projection`` per point, in order: (status, u_px, v_px), u and v None unless status
        is "ok" ("behind_camera", "past_distortion_radius", "outside_image", "beyond_horizon"
        otherwise: the line of sight passes more than 1 km inside the Earth, e.g. a track at
        lat/lon 0, 0), and its ``depth_m`` (camera-frame z, metres). Sent in batches
        of ``batch_size`` points (no RPC for none), with ``versions``, ``mapper_stale``,
        ``timeout_s`` and the ``VersionMismatchError`` rule of pixel_to_wgs84.
        """
        names = PROJECTION_STATUS_NAMES
        points = _as_sequence(points)
        batches = _Batches(self, "wgs84_to_pixel", len(points), batch_size, timeout_s)
        out = Projections()
        for start, stop in batches:
            resp = batches.send(
                start,
                stop,
                lambda: self.wgs84_to_pixel_raw(
                    site_id, camera_id, points[start:stop], batches.deadline_s(start)
                ),
            )
            if resp is None:
                continue
            batches.answered((start, stop), resp)
            for p in resp.projections:
                status = names.get(p.status, "unknown")
                ok = status == "ok"
                out.append(
                    Projection(status, p.u_px if ok else None, p.v_px if ok else None, p.depth_m)
                )
        return batches.result(out)

    # --- numpy ----------------------------------------------------------------------------------
    def pixel_to_wgs84_array(
        self,
        site_id: str,
        camera_id: str,
        uv_px: "np.ndarray",
        batch_size: int = 100000,
        include_covariance: bool = False,
        timeout_s: Optional[float] = None,
    ) -> ArrayResult:
        """Locates an (N, 2) array of raw pixels (u, v).

        Returns arrays of length N: ``status`` (int8 LocationStatus codes; ``STATUS_NAMES`` maps
        them), ``lat_deg``, ``lon_deg``, ``alt_m``, ``xyz_lidar_m`` (N, 3), ``range_m``,
        ``extrapolated`` (bool), ``horizontal_error_95_m`` (NaN where not estimated: learned
        mappers) and ``horizontal_covariance_enu_m2`` (N, 2, 2; east, north; NaN where not
        estimated or not asked for with ``include_covariance``). Positions are NaN where the
        status is not ok. A non-finite pixel is an ``RpcError`` INVALID_ARGUMENT naming it
        (``u_px[i]`` or ``v_px[i]``, i its row in ``uv_px``). The pixels and the answers travel
        as packed arrays (the request's ``u_px``/``v_px``, the response's ``columns``), which
        convert to numpy several times faster than per-pixel messages.
        Sent in batches of ``batch_size`` pixels; the dict's ``versions`` and ``mapper_stale``
        attributes, ``timeout_s`` and the ``VersionMismatchError`` rule are pixel_to_wgs84's.
        """
        if np is None:
            raise ImportError("pixel_to_wgs84_array needs numpy")
        uv = np.asarray(_as_sequence(uv_px), dtype=np.float64)
        if uv.ndim == 1 and uv.size == 0:
            uv = uv.reshape(0, 2)  # np.array([]) is (0,): no pixels
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv_px: expected shape (N, 2), got {uv.shape}")
        n = uv.shape[0]
        out = ArrayResult(
            status=np.zeros(n, dtype=np.int8),
            lat_deg=np.full(n, np.nan),
            lon_deg=np.full(n, np.nan),
            alt_m=np.full(n, np.nan),
            xyz_lidar_m=np.full((n, 3), np.nan),
            range_m=np.full(n, np.nan),
            extrapolated=np.zeros(n, dtype=bool),
            horizontal_error_95_m=np.full(n, np.nan),
            horizontal_covariance_enu_m2=np.full((n, 2, 2), np.nan),
        )
        batches = _Batches(self, "pixel_to_wgs84_array", n, batch_size, timeout_s)
        for start, stop in batches:
            # The pixels and the answers as packed arrays (the request's u_px/v_px and columns):
            # converted in C, not an element at a time.
            resp = batches.send(
                start,
                stop,
                lambda: self.pixel_to_wgs84_columns_raw(
                    site_id, camera_id, uv[start:stop, 0], uv[start:stop, 1], include_covariance,
                    batches.deadline_s(start),
                ),
            )
            if resp is None:
                continue
            if stop > start and not resp.HasField("columns"):
                # A server that predates columns ignored the arrays and located nothing: this
                # batch again as messages.
                resp = batches.send(
                    start,
                    stop,
                    lambda: self.pixel_to_wgs84_raw(
                        site_id, camera_id, uv[start:stop].tolist(), include_covariance,
                        batches.deadline_s(start),
                    ),
                )
                if resp is None:
                    continue
                batches.answered((start, stop), resp)
                _fill_from_locations(out, start, resp)
                continue
            batches.answered((start, stop), resp)
            col = resp.columns
            lengths = {len(col.status), len(col.extrapolated), len(col.lat_deg), len(col.lon_deg),
                       len(col.alt_m), len(col.x_lidar_m), len(col.y_lidar_m), len(col.z_lidar_m),
                       len(col.range_m), len(col.horizontal_error_95_m)}
            if include_covariance:
                lengths |= {len(col.cov_east_east_m2), len(col.cov_east_north_m2),
                            len(col.cov_north_north_m2)}
            self._require_column_lengths("PixelToWGS84", stop - start, "pixels", lengths)
            out["status"][start:stop] = np.frombuffer(col.status, dtype=np.uint8)
            out["extrapolated"][start:stop] = np.frombuffer(col.extrapolated, dtype=np.uint8) != 0
            for key, field in (("lat_deg", col.lat_deg), ("lon_deg", col.lon_deg),
                               ("alt_m", col.alt_m), ("range_m", col.range_m)):
                out[key][start:stop] = np.array(field, dtype=np.float64)
            for axis, field in enumerate((col.x_lidar_m, col.y_lidar_m, col.z_lidar_m)):
                out["xyz_lidar_m"][start:stop, axis] = np.array(field, dtype=np.float64)
            bound = np.array(col.horizontal_error_95_m, dtype=np.float64)
            bound[bound == 0] = np.nan  # not estimated (a learned mapper)
            out["horizontal_error_95_m"][start:stop] = bound
            if include_covariance:
                ee, en, nn = (np.array(f, dtype=np.float64) for f in
                              (col.cov_east_east_m2, col.cov_east_north_m2, col.cov_north_north_m2))
                cov = out["horizontal_covariance_enu_m2"]
                cov[start:stop, 0, 0] = ee
                cov[start:stop, 0, 1] = en
                cov[start:stop, 1, 0] = en
                cov[start:stop, 1, 1] = nn
        return batches.result(out)

    def wgs84_to_pixel_array(
        self,
        site_id: str,
        camera_id: str,
        lat_lon_alt: "np.ndarray",
        batch_size: int = 100000,
        timeout_s: Optional[float] = None,
    ) -> ArrayResult:
        """Projects an (N, 3) array of (lat_deg, lon_deg, alt_m) into the camera's raw image.

        Returns ``status`` (int8 ProjectionStatus codes; ``PROJECTION_STATUS_NAMES`` maps them),
        ``uv_px`` (N, 2; NaN unless ok) and ``depth_m`` (camera-frame z). Heights are above the
        WGS84 ellipsoid. A float32 (or smaller) array is refused (ValueError): it holds a
        latitude or longitude only to about 0.2-0.4 m, which moves far points by pixels. A non-finite value or a latitude or longitude out of range
        is an ``RpcError`` INVALID_ARGUMENT naming it (``lat_deg[i]``, i its row). The points
        and the answers travel as packed arrays (the request's ``lat_deg``/``lon_deg``/``alt_m``,
        the response's ``columns``). Sent in batches of ``batch_size`` points; the dict's
        ``versions`` and ``mapper_stale`` attributes, ``timeout_s`` and the
        ``VersionMismatchError`` rule are pixel_to_wgs84's.
        """
        if np is None:
            raise ImportError("wgs84_to_pixel_array needs numpy")
        dtype = getattr(lat_lon_alt, "dtype", None)
        if dtype is not None and dtype.kind == "f" and dtype.itemsize < 8:
            # Half the spacing of the largest |degree| given, in metres of latitude.
            degrees = np.abs(np.asarray(lat_lon_alt, dtype=np.float64).reshape(-1)[:2])
            largest = float(degrees.max()) if degrees.size else 90.0
            rounded_m = np.spacing(np.asarray(largest, dtype)) / 2 * 111.2e3
            raise ValueError(
                f"lat_lon_alt: {dtype} holds a latitude or longitude only to about "
                f"{rounded_m:.2g} m here; pass float64 from the source (a cast now cannot restore "
                "what was rounded)"
            )
        pts = np.asarray(_as_sequence(lat_lon_alt), dtype=np.float64)
        if pts.ndim == 1 and pts.size == 0:
            pts = pts.reshape(0, 3)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"lat_lon_alt: expected shape (N, 3), got {pts.shape}")
        n = pts.shape[0]
        status = np.zeros(n, dtype=np.int8)
        uv = np.full((n, 2), np.nan)
        depth = np.full(n, np.nan)
        batches = _Batches(self, "wgs84_to_pixel_array", n, batch_size, timeout_s)
        for start, stop in batches:
            resp = batches.send(
                start,
                stop,
                lambda: self.wgs84_to_pixel_columns_raw(
                    site_id, camera_id, pts[start:stop, 0], pts[start:stop, 1], pts[start:stop, 2],
                    batches.deadline_s(start),
                ),
            )
            if resp is None:
                continue
            if stop > start and resp.HasField("columns"):
                batches.answered((start, stop), resp)
                col = resp.columns
                lengths = {len(col.status), len(col.u_px), len(col.v_px), len(col.depth_m)}
                self._require_column_lengths("WGS84ToPixel", stop - start, "points", lengths)
                status[start:stop] = np.frombuffer(col.status, dtype=np.uint8)
                uv[start:stop, 0] = np.array(col.u_px, dtype=np.float64)
                uv[start:stop, 1] = np.array(col.v_px, dtype=np.float64)
                depth[start:stop] = np.array(col.depth_m, dtype=np.float64)
                continue
            if stop > start:
                # A server that predates columns ignored the arrays and projected nothing: this
                # batch again as messages.
                resp = batches.send(
                    start,
                    stop,
                    lambda: self.wgs84_to_pixel_raw(
                        site_id, camera_id, pts[start:stop].tolist(), batches.deadline_s(start)
                    ),
                )
                if resp is None:
                    continue
            batches.answered((start, stop), resp)
            got = resp.projections
            if len(got) != stop - start:
                raise RpcError(
                    "INTERNAL",
                    f"WGS84ToPixel answered {len(got)} projections for {stop - start} points",
                    self.last_request_id,
                )
            status[start:stop] = [p.status for p in got]
            uv[start:stop] = [(p.u_px, p.v_px) for p in got]
            depth[start:stop] = [p.depth_m for p in got]
        uv[status != pb.PROJECTION_STATUS_OK] = np.nan
        return batches.result(ArrayResult(status=status, uv_px=uv, depth_m=depth))

    def _require_column_lengths(self, rpc: str, n: int, items: str, lengths: set) -> None:
        """INTERNAL unless every column of a batch's answer holds its n items (a server's fault,
        not the caller's)."""
        if lengths != {n}:
            raise RpcError(
                "INTERNAL",
                f"{rpc} answered {n} {items} with columns of lengths {sorted(lengths)}",
                self.last_request_id,
            )

    @staticmethod
    def _locations(resp: pb.PixelToWGS84Response) -> List[Location]:
        out: List[Location] = []
        for loc in resp.locations:
            status = STATUS_NAMES.get(loc.status, "unknown")
            if status != "ok":
                out.append(Location(status=status))
                continue
            out.append(
                Location(
                    status=status,
                    lat_deg=loc.wgs84.lat_deg,
                    lon_deg=loc.wgs84.lon_deg,
                    alt_m=loc.wgs84.alt_m,
                    x_lidar_m=loc.point_lidar.x_m,
                    y_lidar_m=loc.point_lidar.y_m,
                    z_lidar_m=loc.point_lidar.z_m,
                    range_m=loc.range_m,
                    extrapolated=loc.extrapolated,
                    horizontal_error_95_m=_bound(loc.horizontal_error_95_m, None),
                    horizontal_covariance_enu_m2=(
                        _covariance(loc.horizontal_covariance_enu)
                        if loc.HasField("horizontal_covariance_enu")
                        else None
                    ),
                )
            )
        return out
