"""Data-parallel training against one process: the same dynamics run, one process and
``torchrun`` with two, and the validation error each reaches.

Run: ``python bench/torchrun_parity.py [--quick] [--control]`` (default: 12 000 training scenes
of ``data/push``, 15 epochs, about 3 + 5 minutes on 2 cores; ``--quick``: 1 000 scenes, 3
epochs, a check that it works).

Runs of ``sqpd train dynamics`` with the same data, seed and epochs: one process on one torch
thread (the baseline) and ``torchrun --standalone --nproc_per_node=2`` (gloo on loopback), one
thread per process; with ``--control`` also one process on two threads, whose matrix products
round differently: the same arithmetic up to float32 rounding, so its distance from the
baseline is what rounding alone moves a run (on a quiet machine only: two threads on shared
cores crawl). ``bench/training_rounding.py`` measures that spread in one process. Prints a
table of the final and the best
validation position error (cm) and yaw error (deg) of each run and their ratios to the
baseline; the two-process run is within tolerance when its best error is within 2 % of the
baseline's.

Why the control: the training is sensitive to float32 rounding early on (a float64 run of
the one-process and the two-shares arithmetic gives the same curve to 4 digits over 12 epochs,
while float32 runs that only change the order of the samples in each batch land on one of two
curves after the first epoch). The distributed run sums the same gradients in another order,
so it differs from one process as much as, and no more than, a reordering does.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SRC = Path(__file__).resolve().parent.parent / "src"
TOLERANCE = 0.02


def _train(data: str, out: Path, processes: int, args: argparse.Namespace, *extra: str) -> float:
    """Run one training; return its wall time (s)."""
    train = ["-m", "sqpd.service.cli", "train", "dynamics", "--data", data, "--out", str(out),
             "--epochs", str(args.epochs), "--max-train", str(args.max_train),
             *extra]  # fmt: skip
    if processes == 1:
        command = [sys.executable, *train]
    else:
        torchrun = Path(sys.executable).parent / "torchrun"
        command = [str(torchrun), "--standalone", f"--nproc_per_node={processes}", *train]
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1",
           "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1"}  # fmt: skip
    start = time.perf_counter()
    run = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{run.stdout[-2000:]}{run.stderr[-2000:]}")
    return time.perf_counter() - start


def _curves(folder: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (folder / "curves.jsonl").read_text().splitlines()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1 000 scenes, 3 epochs")
    parser.add_argument("--data", default="data/push", help="dataset folder")
    parser.add_argument("--max-train", type=int, default=None, help="training scenes (12000)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs (15)")
    parser.add_argument("--out", default=None, help="keep the runs here (default: a temp dir)")
    parser.add_argument(
        "--control", action="store_true", help="also one process on two threads (quiet machine)"
    )
    args = parser.parse_args(argv)
    args.max_train = args.max_train or (1000 if args.quick else 12000)
    args.epochs = args.epochs or (3 if args.quick else 15)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="torchrun-parity-"))
    runs = {
        "1 process, 1 thread": (1, ("--threads", "1")),
        "torchrun, 2 processes of 1 thread": (2, ("--threads", "1")),
    }
    if args.control:
        runs["1 process, 2 threads (rounding control)"] = (1, ("--threads", "2"))
    rows = []
    for k, (name, (processes, extra)) in enumerate(runs.items()):
        folder = root / f"run{k}"
        if folder.exists():
            shutil.rmtree(folder)
        wall = _train(args.data, folder, processes, args, *extra)
        curves = _curves(folder)
        best = min(curves, key=lambda c: c["val_position_error_cm"])
        rows.append((name, curves[-1], best, wall))
        print(f"{name}: {wall:.0f} s", file=sys.stderr, flush=True)
    base_last, base_best = rows[0][1], rows[0][2]
    print(f"\n{args.max_train} training scenes of {args.data}, {args.epochs} epochs\n")
    print("| run | final position (cm) | final yaw (deg) | best position (cm) (epoch) "
          "| final ÷ 1 process | best ÷ 1 process | wall (s) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for name, last, best, wall in rows:
        print(
            f"| {name} | {last['val_position_error_cm']:.4f} | "
            f"{last['val_orientation_error_deg']:.3f} | {best['val_position_error_cm']:.4f} "
            f"({best['epoch']}) | "
            f"{last['val_position_error_cm'] / base_last['val_position_error_cm']:.4f} | "
            f"{best['val_position_error_cm'] / base_best['val_position_error_cm']:.4f} | "
            f"{wall:.0f} |"
        )
    ratio = rows[1][2]["val_position_error_cm"] / base_best["val_position_error_cm"]
    verdict = "within" if abs(ratio - 1) <= TOLERANCE else "NOT within"
    print(f"\ntorchrun's best validation position error is {verdict} {TOLERANCE:.0%} of one "
          f"process's ({ratio:.4f}); runs in {root}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
