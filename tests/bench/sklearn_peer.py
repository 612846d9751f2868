"""Peer for tests/bench/perf_bench_main.cc: scikit-learn's RandomForestRegressor on the same pairs.

Usage: sklearn_peer.py PAIRS.f32 QUERIES.f32 TREES MIN_SAMPLES_LEAF MAX_DEPTH
PAIRS holds float32 rows (u, v, x, y, z); QUERIES float32 rows (u, v). Prints
"<training seconds> <predicted pixels per second>" (one core: n_jobs=1).
"""
import sys
import time

import numpy as np
from sklearn.ensemble import RandomForestRegressor


def main() -> None:
    pairs = np.fromfile(sys.argv[1], dtype=np.float32).reshape(-1, 5)
    queries = np.fromfile(sys.argv[2], dtype=np.float32).reshape(-1, 2)
    trees, min_leaf, depth = int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    rf = RandomForestRegressor(
        n_estimators=trees,
        min_samples_leaf=min_leaf,
        max_depth=depth,
        max_features=1.0,  # both inputs at every split, as core/forest
        bootstrap=True,
        n_jobs=1,
        random_state=1,
    )
    t0 = time.perf_counter()
    rf.fit(pairs[:, :2], pairs[:, 2:])
    train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rf.predict(queries)
    predict_s = time.perf_counter() - t0
    print(f"{train_s:.4f} {len(queries) / predict_s:.1f}")


if __name__ == "__main__":
    main()
