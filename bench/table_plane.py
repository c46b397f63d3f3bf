"""Benchmark of the service's table step on the R path against the recognition it precedes.

Run: ``python bench/table_plane.py [--quick]``. Prints one Markdown table: per cloud kind, the
p50 and p90 of :func:`sqpd.service.table_height.for_cloud` (the table-plane fit, its removal
and the table height) beside the p50 of the service's recognition of the same cloud
(``ModelCore.recognize`` on the bundled models, default segmenter; it includes the table step),
and the ratio table step / recognition. Clouds: simulated MuJoCo scenes of 3 objects seen by the
official camera (``sqpd.client.sim``), clean (2048 points, table removed by the simulator) and
raw (20 000 points, table included). One torch thread; wall-clock ``time.perf_counter``.
About 1 minute on 2 cores (``--quick``: 15 s).
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.repulsion import machine, ms, quantile, table
from sqpd.client.schema import RecognizeRequest
from sqpd.client.sim.camera import CloudConfig
from sqpd.client.sim.episode import SceneConfig, simulate_scene
from sqpd.models.threads import set_torch_threads
from sqpd.service.core import ModelCore
from sqpd.service.table_height import for_cloud


def clouds(scenes: int) -> dict[str, list[np.ndarray]]:
    """Clean and raw camera clouds of ``scenes`` simulated 3-object scenes (metres)."""
    clean = SceneConfig(n_objects=3)
    raw = SceneConfig(n_objects=3, cloud=CloudConfig(n_points=20_000, remove_table=False))
    return {
        "clean, 2048 points": [
            simulate_scene(clean, 7, 2, i)[0]["cloud_before"] for i in range(scenes)
        ],
        "raw, 20 000 points (table included)": [
            simulate_scene(raw, 7, 2, i)[0]["cloud_before"] for i in range(scenes)
        ],
    }


def timed(call: Callable[[], object], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        out.append(time.perf_counter() - start)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer scenes and repeats")
    args = parser.parse_args()
    set_torch_threads(1)
    scenes, repeats = (3, 5) if args.quick else (10, 20)
    core = ModelCore.load(None)
    core.warm_up()
    rows = []
    for kind, batch in clouds(scenes).items():
        table_s: list[float] = []
        recognise_s: list[float] = []
        for cloud in batch:
            request = RecognizeRequest.model_validate({"point_cloud": {"points": cloud}})
            table_s += timed(partial(for_cloud, cloud, None), repeats)
            recognise_s += timed(partial(core.recognize, [request]), max(1, repeats // 4))
        rows.append(
            [
                kind,
                ms(quantile(table_s, 0.5)),
                ms(quantile(table_s, 0.9)),
                ms(quantile(recognise_s, 0.5)),
                f"{quantile(table_s, 0.5) / quantile(recognise_s, 0.5):.3f}",
            ]
        )
    print(f"# table step of the R path, {datetime.date.today()}")
    print(f"{machine()}; load average {os.getloadavg()[0]:.2f}; {scenes} scenes x {repeats}")
    print()
    header = ["cloud", "table step p50 ms", "p90 ms", "recognize p50 ms", "table / recognize"]
    print(table(header, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
