"""Python client throughput: pixel_to_wgs84_array (pixels and answers as packed arrays: the
request's u_px/v_px, the response's columns) against pixel_to_wgs84 (a Pixel and a Location
message a pixel, converted to Location objects), the same pixels against the same server in the
same run, alternating, the better of two rounds each; then the same for projecting the located
positions back (wgs84_to_pixel_array, three arrays and columns, against wgs84_to_pixel).

  PYTHONPATH=build/python /usr/bin/python3 tests/bench/python_locate_bench.py \\
      --server 127.0.0.1:50051 --site SITE --camera CAM [--pixels 200000]

The site must be calibrated (e.g. `roadcalib calibrate --bundle DIR` of a roadcalib-sim bundle).
"""
import argparse
import time

import numpy as np
import roadcalib
from roadcalib.v1 import calibration_pb2 as pb


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--server", required=True)
    p.add_argument("--site", required=True)
    p.add_argument("--camera", required=True)
    p.add_argument("--pixels", type=int, default=200000)
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    a = p.parse_args()
    rng = np.random.default_rng(1)
    # The lower half of the image: mostly road on a roadside camera.
    uv = np.stack([rng.uniform(0, a.width - 1, a.pixels),
                   rng.uniform(a.height / 2, a.height - 1, a.pixels)], axis=1)
    with roadcalib.Client(a.server) as c:
        c.wait_ready(10)
        best = {"array": 0.0, "list": 0.0}
        for _ in range(2):
            t = time.perf_counter()
            arrays = c.pixel_to_wgs84_array(a.site, a.camera, uv)
            best["array"] = max(best["array"], a.pixels / (time.perf_counter() - t))
            t = time.perf_counter()
            located = c.pixel_to_wgs84(a.site, a.camera, uv.tolist())
            best["list"] = max(best["list"], a.pixels / (time.perf_counter() - t))
        ok = arrays["status"] == pb.LOCATION_STATUS_OK
        assert sum(l.status == "ok" for l in located) == int(ok.sum())
        lla = np.stack([arrays["lat_deg"], arrays["lon_deg"], arrays["alt_m"]], axis=1)[ok]
        back = {"array": 0.0, "list": 0.0}
        for _ in range(2):
            t = time.perf_counter()
            projected = c.wgs84_to_pixel_array(a.site, a.camera, lla)
            back["array"] = max(back["array"], len(lla) / (time.perf_counter() - t))
            t = time.perf_counter()
            each = c.wgs84_to_pixel(a.site, a.camera, lla.tolist())
            back["list"] = max(back["list"], len(lla) / (time.perf_counter() - t))
        assert sum(p.status == "ok" for p in each) == int(
            (projected["status"] == pb.PROJECTION_STATUS_OK).sum())
    print("| pixels | pixel_to_wgs84_array px/s | pixel_to_wgs84 px/s | ratio | located |")
    print("|---|---|---|---|---|")
    print(f"| {a.pixels} | {best['array']:.3g} | {best['list']:.3g} | "
          f"{best['array'] / best['list']:.1f}x | {ok.mean():.0%} |")
    print()
    print("| points | wgs84_to_pixel_array pt/s | wgs84_to_pixel pt/s | ratio |")
    print("|---|---|---|---|")
    print(f"| {len(lla)} | {back['array']:.3g} | {back['list']:.3g} | "
          f"{back['array'] / back['list']:.1f}x |")


if __name__ == "__main__":
    main()
