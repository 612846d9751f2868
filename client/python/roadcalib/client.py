"""A thin wrapper over the generated roadcalib.v1 stubs.

Every call carries a deadline; gRPC errors surface as ``RpcError`` with the status code name and
the server's message. Frames and units follow the proto: pixels of the raw image, WGS84 degrees
with ellipsoidal heights in metres, LiDAR-frame metres.
"""

from __future__ import annotations

import dataclasses
import uuid
from typing import Iterable, Iterator, List, Optional, Sequence, Tuple

import grpc

try:  # numpy is optional: only the *_array methods need it
    import numpy as np
except ImportError:  # pragma: no cover
    np = None

from roadcalib.v1 import calibration_pb2 as pb
from roadcalib.v1 import calibration_pb2_grpc as pb_grpc

STATUS_NAMES = {
    pb.LOCATION_STATUS_OK: "ok",
    pb.LOCATION_STATUS_INVALID_PIXEL: "invalid_pixel",
    pb.LOCATION_STATUS_OUTSIDE_IMAGE: "outside_image",
    pb.LOCATION_STATUS_UNDISTORT_FAILED: "undistort_failed",
    pb.LOCATION_STATUS_ABOVE_HORIZON: "above_horizon",
    pb.LOCATION_STATUS_OFF_ROAD: "off_road",
}


def _bound(radius_m: float, not_estimated):
    # The wire's 0 means "not estimated" (learned mappers): a tracker must not read it as no error.
    return not_estimated if radius_m == 0 else radius_m


def _covariance(c: "pb.HorizontalCovariance") -> Tuple[Tuple[float, float], Tuple[float, float]]:
    return ((c.east_east_m2, c.east_north_m2), (c.east_north_m2, c.north_north_m2))


class RpcError(Exception):
    """A failed call: ``code`` is the gRPC status code name (e.g. ``NOT_FOUND``)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclasses.dataclass(frozen=True)
class Location:
    """One located pixel. Position fields are None unless ``status == "ok"``."""

    status: str
    lat_deg: Optional[float] = None
    lon_deg: Optional[float] = None
    alt_m: Optional[float] = None  # ellipsoidal height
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
    ):
        """``tls_ca_file``: PEM roots of the server's certificate (TLS); ``tls_cert_file`` and
        ``tls_key_file``: this client's certificate (mTLS; ValueError without ``tls_ca_file``);
        ``token``: sent as
        ``authorization: Bearer <token>`` on every call."""
        limit = max_message_mb * 1024 * 1024
        options = [
            ("grpc.max_send_message_length", limit),
            ("grpc.max_receive_message_length", limit),
        ]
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
        self.stub = pb_grpc.CalibrationServiceStub(self._channel)
        self.deadline_s = deadline_s
        self.calibrate_deadline_s = calibrate_deadline_s
        self.last_mapper_stale = False
        # Per client, like last_mapper_stale: share a Client across threads only for calls that
        # do not read them.
        self.last_damaged_versions: List[pb.DamagedVersion] = []

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            raise RpcError("UNAVAILABLE", f"not connected within {timeout_s} s") from None

    def _metadata(self) -> Tuple[Tuple[str, str], ...]:
        md: Tuple[Tuple[str, str], ...] = (("x-request-id", "py" + uuid.uuid4().hex[:14]),)
        if self._token:
            md += (("authorization", "Bearer " + self._token),)
        return md

    def _call(self, method, request, deadline_s: Optional[float] = None):
        try:
            return method(
                request,
                timeout=deadline_s or self.deadline_s,
                metadata=self._metadata(),
            )
        except grpc.RpcError as e:  # grpc.Call carries code() and details()
            raise RpcError(e.code().name, e.details() or "") from None

    # --- reads -------------------------------------------------------------------------------
    def get_site(self, site_id: str) -> pb.GetSiteResponse:
        return self._call(self.stub.GetSite, pb.GetSiteRequest(site_id=site_id))

    def get_calibration(self, site_id: str, camera_id: str) -> pb.GetCalibrationResponse:
        """The camera's current intrinsics, extrinsics (with their cones), its LiDAR's
        georeference and road residual map, and the mapper's report."""
        return self._call(
            self.stub.GetCalibration, pb.GetCalibrationRequest(site_id=site_id, camera_id=camera_id)
        )

    def list_sites(self, page_size: int = 100) -> Iterator[pb.SiteSummary]:
        token = ""
        while True:
            resp = self._call(
                self.stub.ListSites, pb.ListSitesRequest(page_size=page_size, page_token=token)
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
            )
            out.extend(resp.versions)
            self.last_damaged_versions.extend(resp.damaged_versions)
            token = resp.next_page_token
            if not token:
                return out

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
    def pixel_to_wgs84_raw(
        self,
        site_id: str,
        camera_id: str,
        pixels: Iterable[Tuple[float, float]],
        include_covariance: bool = False,
    ) -> pb.PixelToWGS84Response:
        req = pb.PixelToWGS84Request(
            site_id=site_id,
            camera_id=camera_id,
            include_horizontal_covariance=include_covariance,
        )
        for u, v in pixels:
            req.pixels.add(u_px=float(u), v_px=float(v))
        return self._call(self.stub.PixelToWGS84, req)

    def pixel_to_wgs84(
        self,
        site_id: str,
        camera_id: str,
        pixels: Sequence[Tuple[float, float]],
        batch_size: int = 10000,
        include_covariance: bool = False,
    ) -> List[Location]:
        """Locates raw pixels (u, v); one Location per pixel, in order.

        Sent in batches of ``batch_size`` pixels. ``include_covariance`` also asks for each
        position's ``horizontal_covariance_enu_m2`` (else None; it adds a third to a response).
        ``self.last_mapper_stale`` tells whether an input the answering mapper was built from
        (intrinsics, extrinsics, road model) now has a newer version with other content.
        """
        out: List[Location] = []
        self.last_mapper_stale = False
        for start in range(0, len(pixels), batch_size):
            resp = self.pixel_to_wgs84_raw(
                site_id, camera_id, pixels[start : start + batch_size], include_covariance
            )
            self.last_mapper_stale = self.last_mapper_stale or resp.mapper_stale
            out.extend(self._locations(resp))
        return out

    def wgs84_to_pixel(
        self,
        site_id: str,
        camera_id: str,
        points: Sequence[Tuple[float, float, float]],
    ) -> List[Tuple[str, Optional[float], Optional[float]]]:
        """Projects (lat_deg, lon_deg, alt_m) points into the camera's raw image.

        One (status, u_px, v_px) per point, in order; u and v are None unless status is "ok"
        ("behind_camera", "past_distortion_radius", "outside_image" otherwise).
        ``self.last_mapper_stale`` as for pixel_to_wgs84.
        """
        req = pb.WGS84ToPixelRequest(site_id=site_id, camera_id=camera_id)
        for lat, lon, alt in points:
            req.points.add(lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt))
        resp = self._call(self.stub.WGS84ToPixel, req)
        self.last_mapper_stale = resp.mapper_stale
        names = {
            pb.PROJECTION_STATUS_OK: "ok",
            pb.PROJECTION_STATUS_BEHIND_CAMERA: "behind_camera",
            pb.PROJECTION_STATUS_PAST_DISTORTION_RADIUS: "past_distortion_radius",
            pb.PROJECTION_STATUS_OUTSIDE_IMAGE: "outside_image",
        }
        out: List[Tuple[str, Optional[float], Optional[float]]] = []
        for p in resp.projections:
            status = names.get(p.status, "unknown")
            out.append((status, p.u_px, p.v_px) if status == "ok" else (status, None, None))
        return out

    # --- numpy ----------------------------------------------------------------------------------
    def pixel_to_wgs84_array(
        self,
        site_id: str,
        camera_id: str,
        uv_px: "np.ndarray",
        batch_size: int = 100000,
        include_covariance: bool = False,
    ) -> "dict[str, np.ndarray]":
        """Locates an (N, 2) array of raw pixels (u, v).

        Returns arrays of length N: ``status`` (int8 LocationStatus codes; ``STATUS_NAMES`` maps
        them), ``lat_deg``, ``lon_deg``, ``alt_m``, ``xyz_lidar_m`` (N, 3), ``range_m``,
        ``extrapolated`` (bool), ``horizontal_error_95_m`` (NaN where not estimated: learned
        mappers) and ``horizontal_covariance_enu_m2`` (N, 2, 2; east, north; NaN where not
        estimated or not asked for with ``include_covariance``). Positions are NaN where the
        status is not ok. A non-finite pixel is an ``RpcError`` INVALID_ARGUMENT naming it.
        """
        if np is None:
            raise ImportError("pixel_to_wgs84_array needs numpy")
        uv = np.asarray(uv_px, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv_px: expected shape (N, 2), got {uv.shape}")
        n = uv.shape[0]
        out = {
            "status": np.zeros(n, dtype=np.int8),
            "lat_deg": np.full(n, np.nan),
            "lon_deg": np.full(n, np.nan),
            "alt_m": np.full(n, np.nan),
            "xyz_lidar_m": np.full((n, 3), np.nan),
            "range_m": np.full(n, np.nan),
            "extrapolated": np.zeros(n, dtype=bool),
            "horizontal_error_95_m": np.full(n, np.nan),
            "horizontal_covariance_enu_m2": np.full((n, 2, 2), np.nan),
        }
        self.last_mapper_stale = False
        for start in range(0, n, batch_size):
            chunk = uv[start : start + batch_size]
            resp = self.pixel_to_wgs84_raw(site_id, camera_id, chunk.tolist(), include_covariance)
            self.last_mapper_stale = self.last_mapper_stale or resp.mapper_stale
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
                out["horizontal_error_95_m"][i] = _bound(loc.horizontal_error_95_m, np.nan)
                if loc.HasField("horizontal_covariance_enu"):
                    cov = _covariance(loc.horizontal_covariance_enu)
                    out["horizontal_covariance_enu_m2"][i] = cov
        return out

    def wgs84_to_pixel_array(
        self, site_id: str, camera_id: str, lat_lon_alt: "np.ndarray"
    ) -> "dict[str, np.ndarray]":
        """Projects an (N, 3) array of (lat_deg, lon_deg, alt_m) into the camera's raw image.

        Returns ``status`` (int8 ProjectionStatus codes), ``uv_px`` (N, 2; NaN unless ok) and
        ``depth_m`` (camera-frame z).
        """
        if np is None:
            raise ImportError("wgs84_to_pixel_array needs numpy")
        pts = np.asarray(lat_lon_alt, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"lat_lon_alt: expected shape (N, 3), got {pts.shape}")
        req = pb.WGS84ToPixelRequest(site_id=site_id, camera_id=camera_id)
        for lat, lon, alt in pts.tolist():
            req.points.add(lat_deg=lat, lon_deg=lon, alt_m=alt)
        resp = self._call(self.stub.WGS84ToPixel, req)
        self.last_mapper_stale = resp.mapper_stale
        n = pts.shape[0]
        status = np.array([p.status for p in resp.projections], dtype=np.int8).reshape(n)
        uv = np.array([(p.u_px, p.v_px) for p in resp.projections], dtype=np.float64).reshape(n, 2)
        uv[status != pb.PROJECTION_STATUS_OK] = np.nan
        depth = np.array([p.depth_m for p in resp.projections], dtype=np.float64).reshape(n)
        return {"status": status, "uv_px": uv, "depth_m": depth}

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
