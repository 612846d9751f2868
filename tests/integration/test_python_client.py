"""The Python package against a live server: a simulated site calibrated through the CLI, then
located through roadcalib.Client and checked against the simulator's ground truth."""

import csv
import math
import os
import pathlib
import shutil
import signal
import subprocess
import tempfile
import time

import pytest

import roadcalib
from roadcalib.v1 import calibration_pb2 as pb

BIN = pathlib.Path(os.environ.get("ROADCALIB_BINARY_DIR", "build")) / "bin"


def horizontal_error_m(lat1, lon1, lat2, lon2):
    # Local flat-earth on the WGS84 ellipsoid radii of curvature: exact to well below 1 mm over
    # the sub-metre distances compared here.
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi = math.radians(lat1)
    s = math.sin(phi)
    n = a / math.sqrt(1 - e2 * s * s)
    m = a * (1 - e2) / (1 - e2 * s * s) ** 1.5
    dn = math.radians(lat2 - lat1) * m
    de = math.radians(lon2 - lon1) * n * math.cos(phi)
    return math.hypot(dn, de)


def start_server(work, *extra_args):
    """roadcalib-server on a free loopback port with its registry under `work`: (process, port)."""
    port_file = work / "port"
    server = subprocess.Popen(
        [
            str(BIN / "roadcalib-server"),
            "--listen", "127.0.0.1:0",
            "--registry", str(work / "registry"),
            "--port_file", str(port_file),
            *extra_args,
        ],
        stderr=open(work / "server.log", "w"),
    )
    try:
        for _ in range(200):
            if port_file.exists() and port_file.read_text().strip():
                break
            time.sleep(0.05)
        return server, port_file.read_text().strip()
    except BaseException:
        server.kill()  # never leave a server behind a failed start
        raise


@pytest.fixture(scope="module")
def live():
    work = pathlib.Path(tempfile.mkdtemp(prefix="rc_py_"))
    bundle = work / "bundle"
    subprocess.run(
        [str(BIN / "roadcalib-sim"), "--seed", "11", "--site_id", "py-site", "--out", str(bundle)],
        check=True,
        capture_output=True,
    )
    server, port = start_server(work, "--reflection")
    address = f"127.0.0.1:{port}"
    calib = subprocess.run(
        [str(BIN / "roadcalib"), "calibrate", "--server", address, "--bundle", str(bundle)],
        capture_output=True,
        text=True,
    )
    assert calib.returncode == 0, calib.stderr
    yield address, bundle
    server.send_signal(signal.SIGTERM)
    assert server.wait(timeout=30) == 0
    shutil.rmtree(work)


def test_locates_ground_truth(live):
    address, bundle = live
    with open(bundle / "ground_truth" / "queries_truth.csv") as f:
        truth = [r for r in csv.DictReader(row for row in f if not row.startswith("#"))]
    assert len(truth) >= 100
    with roadcalib.Client(address) as client:
        client.wait_ready(10)
        locs = client.pixel_to_wgs84(
            "py-site",
            "cam-1",
            [(float(r["u"]), float(r["v"])) for r in truth],
            include_covariance=True,
        )
    assert len(locs) == len(truth)
    errors = [
        horizontal_error_m(float(t["lat"]), float(t["lon"]), l.lat_deg, l.lon_deg)
        for t, l in zip(truth, locs)
        if l.status == "ok"
    ]
    # Pixels whose road the LiDAR barely saw come back off_road, not wrong.
    assert len(errors) >= 0.75 * len(truth)
    mean = sum(errors) / len(errors)
    print(f"python client: located {len(errors)}/{len(truth)}, mean {mean:.3f} m")
    assert mean < 0.30
    assert all(l.horizontal_error_95_m > 0 for l in locs if l.status == "ok")
    # Each position's covariance is a proper 2x2 one (symmetric, positive definite, in m^2), and
    # at least as wide along its major axis as the 95% radius's 1.96 sigma needs.
    for l in locs:
        if l.status != "ok":
            assert l.horizontal_covariance_enu_m2 is None
            continue
        (ee, en), (ne, nn) = l.horizontal_covariance_enu_m2
        assert en == ne and ee > 0 and nn > 0 and ee * nn - en * en > 0
        major = 0.5 * (ee + nn) + ((0.5 * (ee - nn)) ** 2 + en * en) ** 0.5
        assert 1.959 * major**0.5 <= l.horizontal_error_95_m <= 2.448 * major**0.5 * 1.001

    # The inverse: located positions project back onto their pixels.
    with roadcalib.Client(address) as client:
        ok = [(t, l) for t, l in zip(truth, locs) if l.status == "ok"]
        back = client.wgs84_to_pixel(
            "py-site", "cam-1", [(l.lat_deg, l.lon_deg, l.alt_m) for _, l in ok]
        )
        assert client.last_mapper_stale is False
    assert len(back) == len(ok)
    for (t, _), (status, u, v) in zip(ok, back):
        assert status == "ok"
        assert abs(u - float(t["u"])) < 0.05 and abs(v - float(t["v"])) < 0.05


def test_a_bound_not_estimated_is_none_not_zero():
    # Learned mappers estimate no bound: the wire's 0 must reach a tracker as None / NaN, never as
    # a zero error. No server: the client's mapping of a response it is given.
    resp = pb.PixelToWGS84Response()
    for bound in (0.0, 0.42, math.inf):
        loc = resp.locations.add()
        loc.status = pb.LOCATION_STATUS_OK
        loc.wgs84.lat_deg, loc.wgs84.lon_deg = 48.1, 11.6
        loc.horizontal_error_95_m = bound
    with roadcalib.Client("127.0.0.1:1") as client:
        client.pixel_to_wgs84_raw = lambda *args, **kwargs: resp
        locs = client.pixel_to_wgs84("s", "c", [(1.0, 2.0)] * 3)
        arrays = client.pixel_to_wgs84_array("s", "c", [[1.0, 2.0]] * 3)
    assert [l.horizontal_error_95_m for l in locs] == [None, 0.42, math.inf]
    got = arrays["horizontal_error_95_m"]
    assert math.isnan(got[0]) and got[1] == 0.42 and got[2] == math.inf


def test_numpy_arrays_in_and_out(live):
    import numpy as np

    address, bundle = live
    with open(bundle / "ground_truth" / "queries_truth.csv") as f:
        truth = [r for r in csv.DictReader(row for row in f if not row.startswith("#"))]
    uv = np.array([(float(r["u"]), float(r["v"])) for r in truth])
    with roadcalib.Client(address) as client:
        got = client.pixel_to_wgs84_array(
            "py-site", "cam-1", uv, batch_size=150, include_covariance=True
        )
        scalar = client.pixel_to_wgs84(
            "py-site", "cam-1", [tuple(p) for p in uv], include_covariance=True
        )
        # Not asked for, the covariance stays out (NaN); the rest is the same.
        plain = client.pixel_to_wgs84_array("py-site", "cam-1", uv, batch_size=150)
        assert np.isnan(plain["horizontal_covariance_enu_m2"]).all()
        assert np.array_equal(plain["lat_deg"], got["lat_deg"], equal_nan=True)
        ok = got["status"] == pb.LOCATION_STATUS_OK
        # The same answers as the per-pixel API, NaN where not located.
        for i, loc in enumerate(scalar):
            assert (loc.status == "ok") == bool(ok[i])
            if loc.status == "ok":
                assert got["lat_deg"][i] == loc.lat_deg and got["lon_deg"][i] == loc.lon_deg
                assert got["horizontal_error_95_m"][i] == loc.horizontal_error_95_m
                cov = np.array(loc.horizontal_covariance_enu_m2)
                assert (got["horizontal_covariance_enu_m2"][i] == cov).all()
        assert np.isnan(got["lat_deg"][~ok]).all()
        assert got["xyz_lidar_m"].shape == (len(truth), 3)
        assert got["horizontal_covariance_enu_m2"].shape == (len(truth), 2, 2)
        assert np.isnan(got["horizontal_covariance_enu_m2"][~ok]).all()
        # And back: located positions project onto their pixels.
        lla = np.stack([got["lat_deg"][ok], got["lon_deg"][ok], got["alt_m"][ok]], axis=1)
        back = client.wgs84_to_pixel_array("py-site", "cam-1", lla)
        assert (back["status"] == pb.PROJECTION_STATUS_OK).all()
        assert np.abs(back["uv_px"] - uv[ok]).max() < 0.05
        with pytest.raises(ValueError):
            client.pixel_to_wgs84_array("py-site", "cam-1", np.zeros((3, 3)))


def test_error_codes(live):
    address, _ = live
    with roadcalib.Client(address) as client:
        with pytest.raises(roadcalib.RpcError) as e:
            client.get_site("unknown-site")
        assert e.value.code == "NOT_FOUND"
        with pytest.raises(roadcalib.RpcError) as e:
            client.pixel_to_wgs84("py-site", "cam-1", [(float("nan"), 3.0)])
        assert e.value.code == "INVALID_ARGUMENT"
        assert "pixels[0].u_px" in e.value.message
        sites = [s.site_id for s in client.list_sites(page_size=1)]
        assert "py-site" in sites
        site = client.get_site("py-site")
        kinds = {a.metadata.ref.kind for a in site.artifacts}
        assert pb.ARTIFACT_KIND_MAPPER in kinds
        cal = client.get_calibration("py-site", "cam-1")
        assert cal.lidar_id == site.site.cameras[0].lidar_id
        assert len(cal.extrinsics.T_camera_lidar.matrix_row_major) == 16
        assert len(cal.correspondences) == len(cal.extrinsics.residuals) > 0
        assert cal.mapper.method == pb.MAPPER_METHOD_RAYCAST


def test_server_reflection_lists_the_service(live):
    # grpc.reflection.v1alpha, spoken with hand-encoded protobuf so that the test needs no
    # reflection package: ServerReflectionRequest{list_services: ""} is field 7, length 0.
    address, _ = live
    import grpc

    with grpc.insecure_channel(address) as channel:
        call = channel.stream_stream(
            "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
            request_serializer=lambda b: b,
            response_deserializer=lambda b: b,
        )
        responses = list(call(iter([b"\x3a\x00"]), timeout=10))
    assert responses, "no reflection response"
    assert b"roadcalib.v1.CalibrationService" in responses[0]
    assert b"grpc.health.v1.Health" in responses[0]


def test_list_versions_reports_damaged_files(live):
    # Runs after the tests that locate (it changes the intrinsics and damages their first version).
    address, bundle = live
    registry = bundle.parent / "registry"
    with roadcalib.Client(address) as client:
        cal = client.get_calibration("py-site", "cam-1")
        (here,) = client.pixel_to_wgs84("py-site", "cam-1", [(960.0, 900.0)])
        changed = pb.CameraIntrinsics()
        changed.CopyFrom(cal.intrinsics)
        changed.fx_px += 1.0
        client.calibrate(
            "PutIntrinsics",
            pb.PutIntrinsicsRequest(site_id="py-site", camera_id="cam-1", intrinsics=changed),
        )
        # The mapper was built on the old intrinsics: both directions say so.
        client.wgs84_to_pixel("py-site", "cam-1", [(here.lat_deg, here.lon_deg, here.alt_m)])
        assert client.last_mapper_stale is True
        (first,) = registry.glob("**/intrinsics/cam-1/v00000000000000000001.rca")
        first.write_bytes(b"\x00damaged" + first.read_bytes()[9:])
        versions = client.list_versions("py-site", pb.ARTIFACT_KIND_INTRINSICS, "cam-1")
        assert [v.ref.version for v in versions] == [2]
        (damaged,) = client.last_damaged_versions
        assert damaged.ref.version == 1 and "v00000000000000000001.rca" in damaged.error


def test_tls_and_token(tmp_path):
    def openssl(*args):
        subprocess.run(["/usr/bin/openssl", *args], check=True, capture_output=True)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=ca",
            "-keyout", str(tmp_path / "ca.key"), "-out", str(tmp_path / "ca.pem"))
    (tmp_path / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=server",
            "-keyout", str(tmp_path / "server.key"), "-out", str(tmp_path / "server.csr"))
    openssl("x509", "-req", "-in", str(tmp_path / "server.csr"), "-CA", str(tmp_path / "ca.pem"),
            "-CAkey", str(tmp_path / "ca.key"), "-CAcreateserial", "-days", "2",
            "-extfile", str(tmp_path / "san.ext"), "-out", str(tmp_path / "server.pem"))
    (tmp_path / "tokens").write_text(
        "py-admin-0123456789abcdef calibrate,query\npy-ops-0123456789abcdef admin\n"
    )
    server, port = start_server(
        tmp_path,
        "--tls_cert_file", str(tmp_path / "server.pem"),
        "--tls_key_file", str(tmp_path / "server.key"),
        "--tokens_file", str(tmp_path / "tokens"),
    )
    try:
        address = f"localhost:{port}"
        ca = str(tmp_path / "ca.pem")
        site = pb.SiteConfig(site_id="py-tls")
        with roadcalib.Client(address, tls_ca_file=ca, token="py-admin-0123456789abcdef") as c:
            c.wait_ready(10)
            c.put_site(site, expected_version=0)
            assert [s.site_id for s in c.list_sites()] == ["py-tls"]
            # A read-modify-write that another writer overtook is refused, not merged over.
            current = c.get_site("py-tls")
            version = next(
                a.metadata.ref.version
                for a in current.artifacts
                if a.metadata.ref.kind == pb.ARTIFACT_KIND_SITE
            )
            labelled = pb.SiteConfig()
            labelled.CopyFrom(current.site)
            labelled.labels["owner"] = "a"
            c.put_site(labelled, expected_version=version)
            labelled.labels["owner"] = "b"
            with pytest.raises(roadcalib.RpcError) as e:
                c.put_site(labelled, expected_version=version)
            assert e.value.code == "ABORTED"
            kept = pb.SiteConfig(site_id="py-tls")
            kept.labels["zone"] = "north"
            c.put_site(kept, keep_labels_and_mode=True)
            assert dict(c.get_site("py-tls").site.labels) == {"owner": "a", "zone": "north"}
        with roadcalib.Client(address, tls_ca_file=ca) as c:
            with pytest.raises(roadcalib.RpcError) as e:
                c.put_site(site)
            assert e.value.code == "UNAUTHENTICATED"
        # Deleting takes the admin scope and the site's id twice.
        with roadcalib.Client(address, tls_ca_file=ca, token="py-admin-0123456789abcdef") as c:
            with pytest.raises(roadcalib.RpcError) as e:
                c.delete_site("py-tls", "py-tls")
            assert e.value.code == "PERMISSION_DENIED" and "'admin' scope" in e.value.message
        with roadcalib.Client(address, tls_ca_file=ca, token="py-ops-0123456789abcdef") as ops:
            with pytest.raises(roadcalib.RpcError) as e:
                ops.delete_site("py-tls", "py-tl")
            assert e.value.code == "INVALID_ARGUMENT" and "confirm_site_id" in e.value.message
            trash = ops.delete_site("py-tls", "py-tls")
            assert trash.startswith("py-tls.")
            assert (tmp_path / "registry" / "trash" / trash / "site").is_dir()
            with pytest.raises(roadcalib.RpcError) as e:
                ops.delete_site("py-tls", "py-tls")
            assert e.value.code == "NOT_FOUND"
        # A client certificate without a CA would leave the channel plaintext: refused.
        with pytest.raises(ValueError, match="needs tls_ca_file"):
            roadcalib.Client(address, tls_cert_file=str(tmp_path / "server.pem"),
                             tls_key_file=str(tmp_path / "server.key"))
    finally:
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
