"""The Python package against a live server: a simulated site calibrated through the CLI, then
located through roadcalib.Client and checked against the simulator's ground truth."""

import copy
import csv
import math
import os
import pickle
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


def start_server(work, *extra_args, registry=None, port=0):
    """roadcalib-server on loopback `port` (0: a free one) with its registry under `work` (or
    `registry`, a second replica over another server's): (process, port)."""
    port_file = work / "port"
    port_file.unlink(missing_ok=True)
    server = subprocess.Popen(
        [
            str(BIN / "roadcalib-server"),
            "--listen", f"127.0.0.1:{port}",
            "--registry", str(registry or work / "registry"),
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


def test_options_are_checked_before_any_call():
    # Each would otherwise fail every call (a NaN deadline), or abort inside gRPC (a token with a
    # line end in its header), or fail to connect with an obscure message (no port).
    for kwargs, message in (
        ({"deadline_s": -1.0}, "deadline_s: must be in (0, 86400]"),
        ({"deadline_s": math.nan}, "deadline_s: must be in (0, 86400]"),
        ({"calibrate_deadline_s": 0.0}, "calibrate_deadline_s: must be in (0, 86400]"),
        ({"deadline_s": None}, "deadline_s: must be in (0, 86400]"),
        ({"token": "abc\rdef-0123456789"}, "token: holds '\\r'"),
    ):
        with pytest.raises(ValueError) as e:
            roadcalib.Client("127.0.0.1:1", **kwargs)
        assert message in str(e.value), (kwargs, str(e.value))
    with pytest.raises(ValueError) as e:
        roadcalib.Client("127.0.0.1")
    assert "has no port" in str(e.value)
    # A trailing line end (a token file written on Windows) is trimmed, as the server trims its own.
    with roadcalib.Client("127.0.0.1:1", token="reader-0123456789\r\n") as client:
        assert client._token == "reader-0123456789"


def test_a_bound_not_estimated_is_none_not_zero():
    # Learned mappers estimate no bound: the wire's 0 must reach a tracker as None / NaN, never as
    # a zero error. No server: the client's mapping of a response it is given.
    resp = pb.PixelToWGS84Response()
    for bound in (0.0, 0.42, math.inf):
        loc = resp.locations.add()
        loc.status = pb.LOCATION_STATUS_OK
        loc.wgs84.lat_deg, loc.wgs84.lon_deg = 48.1, 11.6
        loc.horizontal_error_95_m = bound
    columns = pb.PixelToWGS84Response()
    col = columns.columns
    col.status = bytes([pb.LOCATION_STATUS_OK] * 3)
    col.extrapolated = bytes(3)
    for field in (col.lat_deg, col.lon_deg, col.alt_m, col.x_lidar_m, col.y_lidar_m,
                  col.z_lidar_m, col.range_m):
        field.extend([1.0] * 3)
    col.horizontal_error_95_m.extend([0.0, 0.42, math.inf])
    with roadcalib.Client("127.0.0.1:1") as client:
        client.pixel_to_wgs84_raw = lambda *args, **kwargs: resp
        client.pixel_to_wgs84_columns_raw = lambda *args, **kwargs: columns
        locs = client.pixel_to_wgs84("s", "c", [(1.0, 2.0)] * 3)
        arrays = client.pixel_to_wgs84_array("s", "c", [[1.0, 2.0]] * 3)
    assert [l.horizontal_error_95_m for l in locs] == [None, 0.42, math.inf]
    got = arrays["horizontal_error_95_m"]
    assert math.isnan(got[0]) and got[1] == 0.42 and got[2] == math.inf


def test_the_array_call_falls_back_to_messages_for_an_older_server():
    # A server that predates columns ignores u_px/v_px and answers no columns: the batch is sent
    # again as Pixel messages and read from its Locations. No server: the responses are given.
    import numpy as np

    old_resp = pb.PixelToWGS84Response(mapper_version=3, georeference_version=7)
    for k in range(2):
        loc = old_resp.locations.add(status=pb.LOCATION_STATUS_OK, range_m=10.0 + k)
        loc.wgs84.lat_deg, loc.wgs84.lon_deg, loc.wgs84.alt_m = 48.0, 11.0 + k, 500.0
        loc.horizontal_error_95_m = 0.3
    old_resp.locations.add(status=pb.LOCATION_STATUS_OFF_ROAD)
    sent = []
    with roadcalib.Client("127.0.0.1:1") as client:
        client.pixel_to_wgs84_columns_raw = lambda *a, **k: (
            sent.append("columns") or pb.PixelToWGS84Response(mapper_version=3, georeference_version=7))
        client.pixel_to_wgs84_raw = lambda s, c, items, *a: sent.append(len(items)) or old_resp
        got = client.pixel_to_wgs84_array("s", "c", np.ones((3, 2)))
    assert sent == ["columns", 3]
    assert list(got["status"]) == [pb.LOCATION_STATUS_OK] * 2 + [pb.LOCATION_STATUS_OFF_ROAD]
    assert list(got["lon_deg"][:2]) == [11.0, 12.0] and np.isnan(got["lon_deg"][2])
    assert list(got["range_m"][:2]) == [10.0, 11.0]
    assert got.versions == roadcalib.Versions(3, 7)


def test_the_projection_array_falls_back_to_messages_for_an_older_server():
    # As for pixels: a server that predates WGS84ToPixel's columns answers none, and the batch is
    # sent again as GeodeticPoint messages.
    import numpy as np

    old_resp = pb.WGS84ToPixelResponse(mapper_version=3, georeference_version=7)
    old_resp.projections.add(status=pb.PROJECTION_STATUS_OK, u_px=10.5, v_px=20.25, depth_m=30.0)
    old_resp.projections.add(status=pb.PROJECTION_STATUS_BEHIND_CAMERA, depth_m=-4.0)
    sent = []
    with roadcalib.Client("127.0.0.1:1") as client:
        client.wgs84_to_pixel_columns_raw = lambda *a, **k: (
            sent.append("columns") or pb.WGS84ToPixelResponse(mapper_version=3, georeference_version=7))
        client.wgs84_to_pixel_raw = lambda s, c, items, *a: sent.append(len(items)) or old_resp
        got = client.wgs84_to_pixel_array("s", "c", np.ones((2, 3)))
    assert sent == ["columns", 2]
    assert list(got["status"]) == [pb.PROJECTION_STATUS_OK, pb.PROJECTION_STATUS_BEHIND_CAMERA]
    assert list(got["uv_px"][0]) == [10.5, 20.25] and np.isnan(got["uv_px"][1]).all()
    assert list(got["depth_m"]) == [30.0, -4.0]
    assert got.versions == roadcalib.Versions(3, 7)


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
        # (The array API's answers come as the response's columns, the per-pixel API's as
        # Location messages: two encodings of the server's answers, compared field by field.)
        for i, loc in enumerate(scalar):
            assert (loc.status == "ok") == bool(ok[i])
            if loc.status == "ok":
                assert got["lat_deg"][i] == loc.lat_deg and got["lon_deg"][i] == loc.lon_deg
                assert got["alt_m"][i] == loc.alt_m and got["range_m"][i] == loc.range_m
                assert tuple(got["xyz_lidar_m"][i]) == (loc.x_lidar_m, loc.y_lidar_m, loc.z_lidar_m)
                assert bool(got["extrapolated"][i]) == loc.extrapolated
                assert got["horizontal_error_95_m"][i] == loc.horizontal_error_95_m
                cov = np.array(loc.horizontal_covariance_enu_m2)
                assert (got["horizontal_covariance_enu_m2"][i] == cov).all()
        assert got["extrapolated"].any() and not got["extrapolated"][~ok].any()
        assert np.isnan(got["range_m"][~ok]).all() and np.isnan(got["xyz_lidar_m"][~ok]).all()
        assert np.isnan(got["lat_deg"][~ok]).all()
        assert got["xyz_lidar_m"].shape == (len(truth), 3)
        assert got["horizontal_covariance_enu_m2"].shape == (len(truth), 2, 2)
        assert np.isnan(got["horizontal_covariance_enu_m2"][~ok]).all()
        # And back: located positions project onto their pixels.
        lla = np.stack([got["lat_deg"][ok], got["lon_deg"][ok], got["alt_m"][ok]], axis=1)
        back = client.wgs84_to_pixel_array("py-site", "cam-1", lla)
        assert (back["status"] == pb.PROJECTION_STATUS_OK).all()
        assert np.abs(back["uv_px"] - uv[ok]).max() < 0.05
        # The array API's answers (the response's columns) are the per-point API's (Projection
        # messages), bit for bit.
        each = client.wgs84_to_pixel("py-site", "cam-1", [tuple(p) for p in lla])
        assert [p.u_px for p in each] == list(back["uv_px"][:, 0])
        assert [p.v_px for p in each] == list(back["uv_px"][:, 1])
        assert [p.depth_m for p in each] == list(back["depth_m"])
        with pytest.raises(ValueError):
            client.pixel_to_wgs84_array("py-site", "cam-1", np.zeros((3, 3)))
        # No pixels, as np.array([]) writes them: no call, nothing answered.
        empty = client.pixel_to_wgs84_array("py-site", "cam-1", np.array([]))
        assert empty["status"].shape == (0,) and empty.versions is None
        # A float32 latitude is rounded to ~0.2-0.4 m at these latitudes, pixels at range: refused.
        with pytest.raises(ValueError) as e:
            client.wgs84_to_pixel_array("py-site", "cam-1", lla.astype(np.float32))
        assert "float32 holds a latitude or longitude only to about" in str(e.value)
        assert roadcalib.PROJECTION_STATUS_NAMES[int(back["status"][0])] == "ok"
        # batch_size is a whole number of items.
        with pytest.raises(ValueError) as e:
            client.pixel_to_wgs84_array("py-site", "cam-1", uv, batch_size=1.5)
        assert "batch_size: must be a whole number" in str(e.value)


def test_timeout_s_bounds_the_whole_split_call(live):
    import numpy as np

    address, _ = live
    uv = np.tile(np.array([[960.0, 900.0]]), (100000, 1))
    with roadcalib.Client(address, deadline_s=30) as client:
        client.wait_ready(10)  # the connection's own time is not the call's
        client.pixel_to_wgs84_array("py-site", "cam-1", uv[:100], batch_size=100)
        start = time.monotonic()
        with pytest.raises(roadcalib.RpcError) as e:
            # 1000 batches of 100 pixels take far longer than 0.1 s; each alone is well within
            # deadline_s: the limit is the call's.
            client.pixel_to_wgs84_array("py-site", "cam-1", uv, batch_size=100, timeout_s=0.1)
        elapsed = time.monotonic() - start
        assert e.value.code == "DEADLINE_EXCEEDED", str(e.value)
        assert "of 100000 items answered" in e.value.message, str(e.value)
        answered = int(e.value.message.split(" passed with ")[1].split(" of ")[0])
        assert 0 <= answered < 100000 and answered % 100 == 0, str(e.value)
        assert elapsed < 2.0, elapsed
        with pytest.raises(ValueError) as v:
            client.pixel_to_wgs84("py-site", "cam-1", [(960.0, 900.0)], timeout_s=0)
        assert "timeout_s: must be None or in (0, 86400]" in str(v.value)
        # Enough time: the same answers as without a timeout.
        a = client.pixel_to_wgs84_array("py-site", "cam-1", uv[:500], batch_size=100, timeout_s=60)
        b = client.pixel_to_wgs84_array("py-site", "cam-1", uv[:500], batch_size=100)
        assert np.array_equal(a["lat_deg"], b["lat_deg"], equal_nan=True)
        assert a["status"][0] == pb.LOCATION_STATUS_OK
        got = client.wgs84_to_pixel(
            "py-site", "cam-1", [(a["lat_deg"][0], a["lon_deg"][0], a["alt_m"][0])], timeout_s=5
        )
        assert got[0].status == "ok"
    # A call after close() is an RpcError, not gRPC's ValueError.
    with pytest.raises(roadcalib.RpcError) as e:
        client.pixel_to_wgs84("py-site", "cam-1", [(960.0, 900.0)])
    assert e.value.code == "CANCELLED" and "closed" in e.value.message


def test_error_codes(live):
    address, _ = live
    with roadcalib.Client(address) as client:
        with pytest.raises(roadcalib.RpcError) as e:
            client.get_site("unknown-site")
        assert e.value.code == "NOT_FOUND"
        assert e.value.error_kind is None  # the server said nothing beyond the code
        with pytest.raises(roadcalib.RpcError) as e:
            client.pixel_to_wgs84("py-site", "cam-1", [(float("nan"), 3.0)])
        assert e.value.code == "INVALID_ARGUMENT"
        assert "pixels[0].u_px" in e.value.message
        # In a call split into batches the error names the caller's index, not the batch's.
        import numpy as np

        uv = np.full((250, 2), [960.0, 900.0])
        uv[230, 1] = float("inf")
        # (The array API sends the pixels as two arrays, which the server names.)
        for locate, name in ((client.pixel_to_wgs84, "pixels[230].v_px"),
                             (client.pixel_to_wgs84_array, "v_px[230]")):
            with pytest.raises(roadcalib.RpcError) as e:
                locate("py-site", "cam-1", uv.tolist(), batch_size=100)
            assert e.value.code == "INVALID_ARGUMENT"
            assert e.value.message.startswith(name), e.value.message
        # Any iterable will do, a generator included.
        gen = client.pixel_to_wgs84("py-site", "cam-1", ((960.0, 900.0 + k) for k in range(3)))
        assert len(gen) == 3
        arr = client.pixel_to_wgs84_array("py-site", "cam-1", ((960.0, 900.0) for _ in range(2)))
        assert len(arr["status"]) == 2
        # A track at lat/lon 0, 0 (uninitialised) is hidden by the Earth, not put in the image.
        (hidden,) = client.wgs84_to_pixel("py-site", "cam-1", [(0.0, 0.0, 0.0)])
        assert hidden == ("beyond_horizon", None, None)
        # Its depth is still the point's (thousands of km along the axis, either way), not 0 ("at
        # the camera"), and the array form gives the same.
        assert math.isfinite(hidden.depth_m) and abs(hidden.depth_m) > 1000, hidden
        arr = client.wgs84_to_pixel_array("py-site", "cam-1", [(0.0, 0.0, 0.0)])
        assert arr["depth_m"][0] == hidden.depth_m
        # A Projection survives copy and pickle (multiprocessing, caches) whole.
        assert pickle.loads(pickle.dumps(hidden)).depth_m == hidden.depth_m
        assert copy.deepcopy(hidden) == hidden and copy.copy(hidden).depth_m == hidden.depth_m
        points = [(48.0, 11.0, 500.0)] * 150
        points[101] = (95.0, 11.0, 500.0)
        # (The array API sends the points as three arrays, which the server names.)
        for project, name in ((client.wgs84_to_pixel, "points[101].lat_deg"),
                              (client.wgs84_to_pixel_array, "lat_deg[101]")):
            with pytest.raises(roadcalib.RpcError) as e:
                project("py-site", "cam-1", points, batch_size=100)
            assert e.value.message.startswith(name), e.value.message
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


def read_truth(bundle):
    with open(bundle / "ground_truth" / "queries_truth.csv") as f:
        return [r for r in csv.DictReader(row for row in f if not row.startswith("#"))]


def test_a_failed_call_carries_its_request_id(live):
    # The x-request-id the client sent (the server echoes it) is on the error and in its str(),
    # and names the server's log line of the call.
    address, bundle = live
    with roadcalib.Client(address) as client:
        with pytest.raises(roadcalib.RpcError) as e:
            client.get_site("no-such-site")
        assert e.value.code == "NOT_FOUND"
        rid = e.value.request_id
        assert rid and rid.startswith("py") and rid == client.last_request_id
        assert f"request_id {rid}" in str(e.value)
        # A locate call fails the same way (and a split one names the failing batch's id).
        with pytest.raises(roadcalib.RpcError) as e:
            client.wgs84_to_pixel("py-site", "cam-1", [(48.2, 11.6, 540.0), (91.0, 11.6, 0.0)])
        assert e.value.code == "INVALID_ARGUMENT" and "points[1].lat_deg" in e.value.message
        located_rid = e.value.request_id
        assert located_rid.startswith("py") and located_rid != rid
    log = bundle.parent / "server.log"
    for _ in range(100):  # the line is written as the call finishes: it may trail the answer
        lines = [l for l in log.read_text().splitlines() if '"event":"rpc"' in l]
        if any(located_rid in l for l in lines):
            break
        time.sleep(0.05)
    (line,) = [l for l in lines if f'"request_id":"{rid}"' in l]
    assert '"rpc":"GetSite"' in line and '"code":"NOT_FOUND"' in line
    (line,) = [l for l in lines if f'"request_id":"{located_rid}"' in l]
    assert '"rpc":"WGS84ToPixel"' in line and '"code":"INVALID_ARGUMENT"' in line
    # A call that never reached a server still names the id it sent.
    with roadcalib.Client("127.0.0.1:1", deadline_s=2) as client:
        with pytest.raises(roadcalib.RpcError) as e:
            client.get_site("py-site")
        assert e.value.code in ("UNAVAILABLE", "DEADLINE_EXCEEDED")
        assert e.value.request_id == client.last_request_id
        assert e.value.request_id in str(e.value)


def test_channel_options_reach_the_channel(live, monkeypatch):
    import grpc

    address, _ = live
    seen = []
    real = grpc.insecure_channel

    def spy(target, options=None, **kwargs):
        seen.append(list(options or ()))
        return real(target, options=options, **kwargs)

    monkeypatch.setattr(grpc, "insecure_channel", spy)
    fusion = [
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 1000),
        ("grpc.keepalive_time_ms", 10000),
    ]
    with roadcalib.Client(address, options=fusion) as client:
        client.wait_ready(10)
        assert client.get_site("py-site").site.site_id == "py-site"
    (options,) = seen
    assert all(o in options for o in fusion)
    assert ("grpc.max_receive_message_length", 1024 * 1024 * 1024) in options
    # The caller's value of an option the client sets replaces it (once, not twice), and the
    # channel does apply it: a 4 KiB receive limit refuses the calibration's larger answer.
    with roadcalib.Client(address, options={"grpc.max_receive_message_length": 4096}) as client:
        client.get_site("py-site")
        with pytest.raises(roadcalib.RpcError) as e:
            client.get_calibration("py-site", "cam-1")
        assert e.value.code == "RESOURCE_EXHAUSTED"
    receive = [o for o in seen[1] if o[0] == "grpc.max_receive_message_length"]
    assert receive == [("grpc.max_receive_message_length", 4096)]
    with pytest.raises(ValueError, match="options"):
        roadcalib.Client(address, options=["grpc.keepalive_time_ms"])


def test_reads_ride_out_a_server_restart(live, tmp_path):
    """A replica over the live registry is stopped (SIGTERM) and started again on its port while
    two clients locate a pixel in a loop, until both have been answered by the new one: with
    retries (a budget longer than a restart takes on a loaded machine) none of the calls fails;
    without them (retry_unavailable_s=0) the calls of the gap fail UNAVAILABLE."""
    import threading

    address, bundle = live
    registry = bundle.parent / "registry"
    server, port = start_server(tmp_path, registry=registry)
    stop, restarted = threading.Event(), threading.Event()
    tallies = {}

    def loop(name, retry_s):
        tally = tallies[name] = {"ok": 0, "ok_after": 0, "failed": {}}
        with roadcalib.Client(f"127.0.0.1:{port}", deadline_s=30, retry_unavailable_s=retry_s) as c:
            c.wait_ready(10)
            while not stop.is_set():
                after = restarted.is_set()
                try:
                    c.pixel_to_wgs84_raw("py-site", "cam-1", [(960.0, 900.0)])
                    tally["ok"] += 1
                    tally["ok_after"] += after
                except roadcalib.RpcError as e:
                    tally["failed"][e.code] = tally["failed"].get(e.code, 0) + 1
                time.sleep(0.005)

    threads = [
        threading.Thread(target=loop, args=("retried", 25.0)),
        threading.Thread(target=loop, args=("once", 0.0)),
    ]
    for t in threads:
        t.start()
    again = None
    try:
        time.sleep(0.5)
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
        again, _ = start_server(tmp_path, registry=registry, port=port)
        restarted.set()
        for _ in range(300):
            if len(tallies) == 2 and all(t["ok_after"] >= 5 for t in tallies.values()):
                break
            time.sleep(0.05)
    finally:
        stop.set()
        for t in threads:
            t.join()
        if again is not None:
            again.send_signal(signal.SIGTERM)
            again.wait(timeout=30)
    print(tallies)
    assert tallies["retried"]["failed"] == {}, tallies
    assert tallies["retried"]["ok_after"] > 0
    assert tallies["once"]["failed"].get("UNAVAILABLE", 0) > 0, tallies
    assert tallies["once"]["ok_after"] > 0
    with pytest.raises(ValueError, match="retry_unavailable_s"):
        roadcalib.Client(address, retry_unavailable_s=-1)


def test_large_calls_are_split_under_the_server_limit(live, tmp_path):
    # A second replica over the same registry that takes at most 250 pixels / points per call:
    # the ~400 queries exceed it in one RPC, and go through split into batches.
    import numpy as np

    address, bundle = live
    uv = np.array([(float(r["u"]), float(r["v"])) for r in read_truth(bundle)])
    assert len(uv) > 250
    with roadcalib.Client(address) as client:
        located = client.pixel_to_wgs84_array("py-site", "cam-1", uv)
        ok = located["status"] == pb.LOCATION_STATUS_OK
        lla = np.stack([located["lat_deg"], located["lon_deg"], located["alt_m"]], axis=1)[ok]
        whole = client.wgs84_to_pixel_array("py-site", "cam-1", lla)
        whole_list = client.wgs84_to_pixel("py-site", "cam-1", lla.tolist())
    assert len(lla) > 250 and whole.versions == located.versions == whole_list.versions
    server, port = start_server(
        tmp_path, "--max_pixels_per_request", "250", registry=bundle.parent / "registry"
    )
    try:
        with roadcalib.Client(f"127.0.0.1:{port}") as client:
            client.wait_ready(10)
            for raw, items in ((client.pixel_to_wgs84_raw, uv), (client.wgs84_to_pixel_raw, lla)):
                with pytest.raises(roadcalib.RpcError) as e:
                    raw("py-site", "cam-1", items.tolist())
                assert e.value.code == "RESOURCE_EXHAUSTED"
                assert "max_pixels_per_request" in e.value.message
            calls = []
            stub = client.stub
            for name in ("PixelToWGS84", "WGS84ToPixel"):
                method = getattr(stub, name)
                setattr(stub, name, lambda req, _m=method, _n=name, **kw: (
                    calls.append((_n, len(req.pixels) + len(req.u_px) if _n == "PixelToWGS84"
                               else len(req.points) + len(req.lat_deg)))
                    or _m(req, **kw)))
            split = client.wgs84_to_pixel_array("py-site", "cam-1", lla, batch_size=250)
            assert calls == [("WGS84ToPixel", 250), ("WGS84ToPixel", len(lla) - 250)]
            split_list = client.wgs84_to_pixel("py-site", "cam-1", lla.tolist(), batch_size=100)
            assert len(calls) == 2 + math.ceil(len(lla) / 100)
            again = client.pixel_to_wgs84_array("py-site", "cam-1", uv, batch_size=250)
            assert calls[-2:] == [("PixelToWGS84", 250), ("PixelToWGS84", len(uv) - 250)]
            # The default batch sizes are over the limit: refused once, then halved until the
            # batches fit, as the CLI's locate does.
            del calls[:]
            halved = client.pixel_to_wgs84_array("py-site", "cam-1", uv)
            assert calls[0] == ("PixelToWGS84", len(uv))
            assert all(n <= 250 for _, n in calls[1:]) and sum(n for _, n in calls[1:]) == len(uv)
            halved_list = client.wgs84_to_pixel("py-site", "cam-1", lla.tolist())
    finally:
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
    # The same answers as one call to the unlimited server, from the same versions.
    assert np.array_equal(split["status"], whole["status"])
    assert np.array_equal(split["uv_px"], whole["uv_px"], equal_nan=True)
    assert np.array_equal(split["depth_m"], whole["depth_m"])
    assert list(split_list) == list(whole_list)
    assert np.array_equal(again["lat_deg"], located["lat_deg"], equal_nan=True)
    assert np.array_equal(halved["lat_deg"], located["lat_deg"], equal_nan=True)
    assert list(halved_list) == list(whole_list)
    assert split.versions == split_list.versions == again.versions == located.versions
    # Each projection unpacks as (status, u_px, v_px) and carries its depth along the axis.
    assert [p.depth_m for p in whole_list] == list(whole["depth_m"])
    assert all(p.status == "ok" and p.u_px == p[1] and p.depth_m > 0 for p in whole_list)


def test_wgs84_to_pixel_array_splits_past_the_default_limit(live):
    # 1.2 M points, over the server's default 1 M per call: the default batch size splits them.
    import numpy as np

    address, bundle = live
    with roadcalib.Client(address) as client:
        (here,) = client.pixel_to_wgs84("py-site", "cam-1", [(960.0, 900.0)])
        assert here.status == "ok"
        n = 1_200_000
        lla = np.empty((n, 3))
        lla[:] = (here.lat_deg, here.lon_deg, here.alt_m)
        lla[:, 0] += np.linspace(-2e-5, 2e-5, n)  # +-2 m north and south of the pixel's point
        got = client.wgs84_to_pixel_array("py-site", "cam-1", lla)
    assert got["uv_px"].shape == (n, 2) and got.versions.mapper_version >= 1
    assert (got["status"] == pb.PROJECTION_STATUS_OK).all()
    assert np.abs(got["uv_px"][n // 2] - (960.0, 900.0)).max() < 0.05


def shifted_georeference(bundle, north_m):
    """A Georeference request from the bundle's control points, every surveyed position moved
    north_m north: a re-survey that moves every located position by as much."""
    req = pb.GeoreferenceRequest(site_id="py-site", lidar_id="lidar-1")
    with open(bundle / "lidars" / "lidar-1" / "control_points.csv") as f:
        for r in csv.DictReader(row for row in f if not row.startswith("#")):
            cp = req.control_points.add(id=r["id"])
            cp.point_lidar.x_m, cp.point_lidar.y_m, cp.point_lidar.z_m = (
                float(r["x"]), float(r["y"]), float(r["z"]))
            cp.wgs84.lat_deg = float(r["lat"]) + north_m / 111_200.0
            cp.wgs84.lon_deg, cp.wgs84.alt_m = float(r["lon"]), float(r["alt"])
            cp.sigma_h_m, cp.sigma_v_m = float(r["sigma_h"]), float(r["sigma_v"])
    return req


def test_a_recalibration_between_batches_is_not_mixed(live):
    # The site is georeferenced again (0.5 m north) while a split call is between two batches:
    # the call raises VersionMismatchError naming both versions, rather than return positions
    # from two georeferences; called again, every answer comes from the new one.
    import numpy as np

    address, bundle = live
    uv = np.array([(float(r["u"]), float(r["v"])) for r in read_truth(bundle)])
    with roadcalib.Client(address) as client, roadcalib.Client(address) as operator:
        before = client.pixel_to_wgs84_array("py-site", "cam-1", uv)
        ok = before["status"] == pb.LOCATION_STATUS_OK
        lla = np.stack([before["lat_deg"], before["lon_deg"], before["alt_m"]], axis=1)[ok]
        north = [0.5]

        def recalibrate_after_first_batch(name):
            raw = getattr(client, name)
            sent = []

            def first_batch_then_recalibrate(*args, **kwargs):
                resp = raw(*args, **kwargs)
                sent.append(client.last_request_id)
                if len(sent) == 1:
                    operator.calibrate("Georeference", shifted_georeference(bundle, north[0]))
                    north[0] = 0.5 - north[0]  # the next one moves it back
                return resp

            setattr(client, name, first_batch_then_recalibrate)
            return sent

        cases = [
            ("pixel_to_wgs84_columns_raw",
             lambda: client.pixel_to_wgs84_array("py-site", "cam-1", uv, batch_size=100)),
            ("pixel_to_wgs84_raw",
             lambda: client.pixel_to_wgs84("py-site", "cam-1", uv.tolist(), batch_size=100)),
            ("wgs84_to_pixel_columns_raw",
             lambda: client.wgs84_to_pixel_array("py-site", "cam-1", lla, batch_size=100)),
            ("wgs84_to_pixel_raw",
             lambda: client.wgs84_to_pixel("py-site", "cam-1", lla.tolist(), batch_size=100)),
        ]
        for name, call in cases:
            versions = client.wgs84_to_pixel("py-site", "cam-1", lla[:1].tolist()).versions
            sent = recalibrate_after_first_batch(name)
            with pytest.raises(roadcalib.VersionMismatchError) as e:
                call()
            delattr(client, name)  # the class's method again
            err = e.value
            assert isinstance(err, roadcalib.RpcError) and err.code == "ABORTED"
            assert err.first == versions
            assert err.other == roadcalib.Versions(
                versions.mapper_version, versions.georeference_version + 1
            )
            # The second batch was the one answered by the new georeference; no third was sent.
            assert sent == [err.first_request_id, err.request_id]
            assert "recalibrated during the call" in str(err) and err.request_id in str(err)
            assert f"georeference v{versions.georeference_version + 1}" in str(err)
            # Called again, one georeference answers it all.
            again = call()
            assert again.versions == err.other and again.mapper_stale is False
            if name == "pixel_to_wgs84_columns_raw":
                moved = [
                    horizontal_error_m(a, b, c, d)
                    for a, b, c, d in zip(before["lat_deg"][ok], before["lon_deg"][ok],
                                          again["lat_deg"][ok], again["lon_deg"][ok])
                ]
                # Mixing would have put answers 0.5 m apart side by side.
                assert min(moved) > 0.45 and max(moved) < 0.55


def test_versions_with_every_result_and_no_mixing(monkeypatch):
    # No server: the wrappers' version rule on responses they are given.
    import numpy as np

    def pixel_response(n, mapper, geo, stale=False):
        resp = pb.PixelToWGS84Response(
            mapper_version=mapper, georeference_version=geo, mapper_stale=stale
        )
        for _ in range(n):
            resp.locations.add(status=pb.LOCATION_STATUS_OFF_ROAD)
        return resp

    def column_response(n, mapper, geo, stale=False):
        resp = pb.PixelToWGS84Response(
            mapper_version=mapper, georeference_version=geo, mapper_stale=stale
        )
        resp.columns.status = bytes([pb.LOCATION_STATUS_OFF_ROAD] * n)
        resp.columns.extrapolated = bytes(n)
        for field in (resp.columns.lat_deg, resp.columns.lon_deg, resp.columns.alt_m,
                      resp.columns.x_lidar_m, resp.columns.y_lidar_m, resp.columns.z_lidar_m,
                      resp.columns.range_m, resp.columns.horizontal_error_95_m):
            field.extend([math.nan] * n)
        return resp

    def point_response(n, mapper, geo, stale=False):
        resp = pb.WGS84ToPixelResponse(
            mapper_version=mapper, georeference_version=geo, mapper_stale=stale
        )
        for _ in range(n):
            resp.projections.add(status=pb.PROJECTION_STATUS_BEHIND_CAMERA, depth_m=-1.0)
        return resp

    def projection_columns(n, mapper, geo, stale=False):
        resp = pb.WGS84ToPixelResponse(
            mapper_version=mapper, georeference_version=geo, mapper_stale=stale
        )
        resp.columns.status = bytes([pb.PROJECTION_STATUS_BEHIND_CAMERA] * n)
        resp.columns.u_px.extend([math.nan] * n)
        resp.columns.v_px.extend([math.nan] * n)
        resp.columns.depth_m.extend([-1.0] * n)
        return resp

    with roadcalib.Client("127.0.0.1:1") as client:
        for raw, make, call in (
            ("pixel_to_wgs84_raw", pixel_response,
             lambda b: client.pixel_to_wgs84("s", "c", [(1.0, 2.0)] * 5, batch_size=b)),
            ("pixel_to_wgs84_columns_raw", column_response,
             lambda b: client.pixel_to_wgs84_array("s", "c", np.ones((5, 2)), batch_size=b)),
            ("wgs84_to_pixel_raw", point_response,
             lambda b: client.wgs84_to_pixel("s", "c", [(48.0, 11.0, 500.0)] * 5, batch_size=b)),
            ("wgs84_to_pixel_columns_raw", projection_columns,
             lambda b: client.wgs84_to_pixel_array("s", "c", np.ones((5, 3)), batch_size=b)),
        ):
            # Same versions in every batch (one stale): the result names them.
            answers = iter([(3, 7, False), (3, 7, True), (3, 7, False)])
            monkeypatch.setattr(
                client, raw, lambda s, c, items, *a: make(len(items), *next(answers))
            )
            got = call(2)
            assert got.versions == roadcalib.Versions(3, 7)
            assert (got.mapper_version, got.georeference_version) == (3, 7)
            assert got.mapper_stale is True and client.last_mapper_stale is True
            # A new mapper (a re-solved extrinsics, retrained) in the third batch: refused.
            answers = iter([(3, 7, False), (3, 7, False), (4, 7, False)])
            with pytest.raises(roadcalib.VersionMismatchError) as e:
                call(2)
            assert e.value.first == roadcalib.Versions(3, 7)
            assert e.value.other == roadcalib.Versions(4, 7)
            assert "items 0-1 were answered by mapper v3, georeference v7" in str(e.value)
            assert "items 4-4 by mapper v4, georeference v7" in str(e.value)
            with pytest.raises(ValueError, match="batch_size"):
                call(0)
            # Nothing to send: no RPC, no versions.
            monkeypatch.setattr(client, raw, lambda *a: pytest.fail("an RPC for no items"))
        assert client.pixel_to_wgs84("s", "c", []).versions is None
        assert client.wgs84_to_pixel_array("s", "c", np.zeros((0, 3))).versions is None
        assert client.wgs84_to_pixel_array("s", "c", np.zeros((0, 3)))["uv_px"].shape == (0, 2)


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


def test_get_site_can_verify_pixel_tables(live):
    # A flipped byte in the mapper's pixel table is seen only when GetSite reads the tables.
    address, bundle = live
    registry = bundle.parent / "registry"
    with roadcalib.Client(address) as client:
        mapper = next(
            a for a in client.get_site("py-site").artifacts
            if a.metadata.ref.kind == pb.ARTIFACT_KIND_MAPPER
        )
        # Every blob (earlier tests may have left tables no mapper names): the current one is
        # among them.
        tables = sorted(registry.glob("sites/py-site/blobs/*.bin"))
        assert tables

        def flip():  # in place, so that flipping again restores what a mapping of it reads
            for table in tables:
                with open(table, "r+b") as f:
                    middle = table.stat().st_size // 2
                    f.seek(middle)
                    byte = f.read(1)[0]
                    f.seek(middle)
                    f.write(bytes([byte ^ 1]))

        flip()
        try:
            assert not client.get_site("py-site").damaged_artifacts
            site = client.get_site("py-site", verify_pixel_tables=True)
            (damaged,) = site.damaged_artifacts
            assert damaged.ref == mapper.metadata.ref
            assert damaged.error.startswith("pixel table: ")
            assert any(t.name in damaged.error for t in tables)
        finally:
            flip()
        assert not client.get_site("py-site", verify_pixel_tables=True).damaged_artifacts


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
        # A damaged version cannot be restored (DATA_LOSS); an intact one can, as the newest.
        with pytest.raises(roadcalib.RpcError) as e:
            client.restore_version("py-site", pb.ARTIFACT_KIND_INTRINSICS, "cam-1", 1)
        assert e.value.code == "DATA_LOSS"
        restored = client.restore_version("py-site", pb.ARTIFACT_KIND_INTRINSICS, "cam-1", 2)
        assert restored.ref.version == 3 and restored.restored_from_version == 2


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
        "py-ops-other-0123456789abcdef admin other-site\n"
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
            # Retention: the three configurations above leave one; the deleted site then goes
            # from the trash.
            with pytest.raises(ValueError, match="keep_versions"):
                ops.prune_site("py-tls", 0)
            pruned = ops.prune_site("py-tls", keep_versions=1)
            assert [r.version for r in pruned.removed_versions] == [1, 2]
            assert pruned.kept_versions == 1 and pruned.freed_bytes > 0
            trash = ops.delete_site("py-tls", "py-tls")
            assert trash.startswith("py-tls.")
            assert (tmp_path / "registry" / "trash" / trash / "site").is_dir()
            with pytest.raises(roadcalib.RpcError) as e:
                ops.delete_site("py-tls", "py-tls")
            assert e.value.code == "NOT_FOUND"
            assert [e.trash_name for e in ops.purge_trash(1, dry_run=True).kept] == [trash]
            # Listed, put back, deleted again.
            assert [e.trash_name for e in ops.list_trash()] == [trash]
            assert ops.undelete_site(trash) == "py-tls"
            with pytest.raises(roadcalib.RpcError) as e:
                ops.undelete_site(trash)
            assert e.value.code == "NOT_FOUND"
            trash = ops.delete_site("py-tls", "py-tls")
        # An admin of other sites neither sees nor purges this site's trash.
        with roadcalib.Client(address, tls_ca_file=ca, token="py-ops-other-0123456789abcdef") as o:
            assert not o.purge_trash(min_age_days=1e-9).removed
            assert not o.list_trash()
            with pytest.raises(roadcalib.RpcError) as e:
                o.undelete_site(trash)
            assert e.value.code == "PERMISSION_DENIED"
            assert (tmp_path / "registry" / "trash" / trash).is_dir()
        with roadcalib.Client(address, tls_ca_file=ca, token="py-ops-0123456789abcdef") as ops:
            purged = ops.purge_trash(min_age_days=1e-9)
            assert [e.trash_name for e in purged.removed] == [trash]
            assert not (tmp_path / "registry" / "trash" / trash).exists()
        # A client certificate without a CA would leave the channel plaintext: refused.
        with pytest.raises(ValueError, match="needs tls_ca_file"):
            roadcalib.Client(address, tls_cert_file=str(tmp_path / "server.pem"),
                             tls_key_file=str(tmp_path / "server.key"))
    finally:
        server.send_signal(signal.SIGTERM)
        assert server.wait(timeout=30) == 0
