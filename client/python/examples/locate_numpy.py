#!/usr/bin/env python3
"""Locate a grid of pixels of a calibrated camera with numpy, and project them back.

    PYTHONPATH=build/python /usr/bin/python3 client/python/examples/locate_numpy.py \\
        --server 127.0.0.1:50051 --site demo-site --camera cam-1

(`scripts/demo.sh --keep-running` leaves such a server and site running.)
"""

import argparse

import numpy as np

import roadcalib
import roadcalib.v1.calibration_pb2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--site", required=True)
    ap.add_argument("--camera", required=True)
    ap.add_argument("--step_px", type=float, default=40.0)
    args = ap.parse_args()

    with roadcalib.Client(args.server) as client:
        client.wait_ready(10)
        us, vs = np.meshgrid(np.arange(0, 1920, args.step_px), np.arange(540, 1080, args.step_px))
        uv = np.stack([us.ravel(), vs.ravel()], axis=1)
        loc = client.pixel_to_wgs84_array(args.site, args.camera, uv)
        ok = loc["status"] == roadcalib.v1.calibration_pb2.LOCATION_STATUS_OK
        # Every answer of one call comes from one mapper version and one georeference version
        # (else VersionMismatchError). A recalibration publishes step by step: until its
        # TrainMapper, calls may pair the old mapper with the new georeference (versions says so).
        print(f"{ok.sum()} of {len(uv)} pixels located by {loc.versions}"
              + (" (mapper stale: retrain it)" if loc.mapper_stale else ""))
        if ok.any():
            bound = loc["horizontal_error_95_m"][ok]
            print(f"range {np.nanmin(loc['range_m']):.1f}-{np.nanmax(loc['range_m']):.1f} m, "
                  f"95% bound median {np.median(bound):.2f} m, max {bound.max():.2f} m")
            lla = np.stack([loc["lat_deg"][ok], loc["lon_deg"][ok], loc["alt_m"][ok]], axis=1)
            back = client.wgs84_to_pixel_array(args.site, args.camera, lla)
            err = np.linalg.norm(back["uv_px"] - uv[ok], axis=1)
            print(f"round trip through WGS84ToPixel: worst {err.max():.2e} px")


if __name__ == "__main__":
    main()
