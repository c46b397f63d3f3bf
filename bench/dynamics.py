"""Benchmark of the dynamics model's inference (encoding + network + decoding), one process.

Run: ``python bench/dynamics.py [--quick] [--save FILE] [--compare FILE]``. Prints Markdown
tables:

(a) latency of :meth:`sqpd.models.nets.dynamics.DynamicsModel.predict` at 1 thread for batches
    of B = 1, 8 and 64 scenes of 4 objects and one scene of 8 objects: p50 and p90 over calls,
    p50 per scene, and the ATen calls of one call as the torch profiler counts them (every
    dispatched operator, nested ones included: ``aten::linear`` counts itself and its
    ``aten::t`` and ``aten::addmm``), of which matrix products (``addmm``, ``mm``, ``bmm``,
    ``baddbmm``, ``convolution``);
(b) the parts of one call for one 4-object scene: the encoding
    (:meth:`~sqpd.models.nets.dynamics.DynamicsModel.encode`), the network on the encoded
    inputs, and the decoding (:meth:`~sqpd.models.nets.dynamics.DynamicsModel.decode`, or
    :func:`~sqpd.models.nets.dynamics_encoding.apply_prediction` where a model has none),
    each timed alone under ``torch.inference_mode()`` (warm caches, so their sum is below
    the p50 of (a)), with its ATen calls;
(c) the target: p50 ≤ 0.6 ms for one 4-object scene on one thread (the GT path's dynamics
    share of its 3 ms budget), with measured / target.

With ``--compare FILE`` (a ``--save`` of an earlier run, e.g. of the previous implementation
on the same machine) every row also shows that run's p50 and ATen calls and the ratio
before / now, so that a change is measured against its baseline; the baseline's machine line is
printed and should match this one. ``--save FILE`` writes this run's numbers as JSON.

Model: the bundled checkpoint (``models/weights/dynamics``, float32, as the service loads it).
Scenes: :func:`sqpd.models.scene_builder.random_scenes` with fixed seeds, exactly n objects,
no penetration; each scene pushed 8 cm behind its object 0, towards it, from a fixed direction
per scene. Calls cycle through several batches of each size after a warm-up. Times are
wall-clock (``time.perf_counter``). About 15 s on 2 cores (``--quick``: 5 s).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import itertools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.profiler import ProfilerActivity, profile

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.repulsion import OtherLoad, machine, quantile, table
from sqpd.models.checkpoints import load_dynamics
from sqpd.models.nets.dynamics import DynamicsModel
from sqpd.models.nets.dynamics_encoding import apply_prediction
from sqpd.models.scene import SceneBatch
from sqpd.models.scene_builder import SceneSpec, random_scenes
from sqpd.models.threads import set_torch_threads

WEIGHTS = Path(__file__).resolve().parent.parent / "models" / "weights" / "dynamics"
#: (B scenes, N objects) of the latency rows.
CASES = ((1, 4), (8, 4), (64, 4), (1, 8))
#: The target p50 of one 4-object scene on one thread, seconds.
TARGET_LATENCY_S = 0.0006
#: ATen operators counted as matrix products in the tables.
MATRIX_OPS = frozenset(
    {"aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm", "aten::convolution"}
)
SEED = 3030


@dataclass(frozen=True)
class Sizes:
    """How much to run: distinct batches per case (calls cycle through them) and timed calls
    per case for B = 1 (larger batches get proportionally fewer, at least ``min_calls``)."""

    batches: int
    calls: int
    min_calls: int


FULL = Sizes(batches=8, calls=1000, min_calls=60)
QUICK = Sizes(batches=4, calls=300, min_calls=20)


@dataclass(frozen=True)
class Push:
    """B scenes and one push each: ``start`` (B, 3) and ``direction`` (B, 3) in metres, world
    frame, and ``table_z`` (B,) metres."""

    scene: SceneBatch
    start: Tensor
    direction: Tensor
    table_z: Tensor


def make_push(scenes: int, objects: int, seed: int) -> Push:
    """``scenes`` seeded scenes of exactly ``objects`` objects, each pushed 8 cm behind its
    object 0 towards it (float32)."""
    spec = SceneSpec(min_objects=objects, max_objects=objects, penetration=None)
    scene = random_scenes(scenes, spec, seed=seed)
    angle = torch.linspace(-3.0, 3.0, scenes) + 0.1 * (seed % 7)
    direction = torch.stack((angle.cos(), angle.sin(), torch.zeros_like(angle)), dim=-1)
    start = scene.positions[:, 0] - 0.08 * direction
    start[:, 2] = 0.01
    return Push(scene, start, direction, torch.zeros(scenes))


def predict(model: DynamicsModel, push: Push) -> None:
    model.predict(push.scene, push.start, push.direction, push.table_z)


def cycled(model: DynamicsModel, pushes: Iterator[Push]) -> None:
    """One prediction on the next batch of ``pushes``."""
    predict(model, next(pushes))


def timed(call: Callable[[], Any], calls: int) -> list[float]:
    """Wall time of ``calls`` calls, seconds each (after 10 untimed ones)."""
    for _ in range(10):
        call()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return times


def aten_calls(call: Callable[[], Any]) -> tuple[int, int]:
    """(all ATen calls, matrix-product calls) of one call, as the torch profiler counts them."""
    call()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        call()
    events = prof.key_averages()
    total = sum(e.count for e in events if e.key.startswith("aten::"))
    matrix = sum(e.count for e in events if e.key in MATRIX_OPS)
    return total, matrix


def us(seconds: float) -> str:
    return f"{1e6 * seconds:.0f}"


def case_key(scenes: int, objects: int) -> str:
    return f"B={scenes},N={objects}"


def latency_section(
    model: DynamicsModel, sizes: Sizes, before: dict[str, Any]
) -> tuple[str, dict[str, Any]]:
    """Table (a) and this run's numbers per case."""
    rows, numbers = [], {}
    for scenes, objects in CASES:
        pushes = [make_push(scenes, objects, SEED + k) for k in range(sizes.batches)]
        calls = max(sizes.min_calls, sizes.calls // scenes)
        meter = OtherLoad()
        times = timed(functools.partial(cycled, model, itertools.cycle(pushes)), calls)
        load = meter.cores()
        total, matrix = aten_calls(functools.partial(predict, model, pushes[0]))
        key = case_key(scenes, objects)
        p50 = quantile(times, 0.5)
        numbers[key] = {"p50_s": p50, "p90_s": quantile(times, 0.9), "aten": total}
        row = [str(scenes), str(objects), us(p50), us(quantile(times, 0.9)), us(p50 / scenes)]
        row += [str(total), str(matrix)]
        old = before.get("latency", {}).get(key)
        if before:
            row += (
                [us(old["p50_s"]), str(old["aten"]), f"{old['p50_s'] / p50:.2f}"]
                if old
                else ["", "", ""]
            )
        rows.append([*row, f"{load:.2f}"])
        print(f"  done: {key}", flush=True)
    header = ["B", "N", "p50 µs", "p90 µs", "p50 µs / scene", "ATen calls", "of which matmul"]
    if before:
        header += ["before p50 µs", "before ATen calls", "before / now"]
    return table([*header, "other load (cores)"], rows), numbers


def parts_section(
    model: DynamicsModel, sizes: Sizes, before: dict[str, Any]
) -> tuple[str, dict[str, Any]]:
    """Table (b) and this run's numbers per part."""
    push = make_push(1, 4, SEED)
    with torch.inference_mode():
        inputs = model.encode(push.scene, push.start, push.direction, push.table_z)
        delta = model.network(inputs.x, inputs.a).masked_fill(~inputs.ego_mask[:, None], 0.0)

    def encode() -> None:
        with torch.inference_mode():
            model.encode(push.scene, push.start, push.direction, push.table_z)

    def network() -> None:
        with torch.inference_mode():
            model.network(inputs.x, inputs.a)

    # The model's decoding (compiled where it has one), else the torch function.
    decoding = getattr(model, "decode", apply_prediction)

    def decode() -> None:
        with torch.inference_mode():
            decoding(inputs, delta)

    rows, numbers = [], {}
    for name, call in (("encoding", encode), ("network", network), ("decoding", decode)):
        p50 = quantile(timed(call, sizes.calls), 0.5)
        total, matrix = aten_calls(call)
        numbers[name] = {"p50_s": p50, "aten": total}
        row = [name, us(p50), str(total), str(matrix)]
        old = before.get("parts", {}).get(name)
        if before:
            row += (
                [us(old["p50_s"]), str(old["aten"]), f"{old['p50_s'] / p50:.2f}"]
                if old
                else ["", "", ""]
            )
        rows.append(row)
    header = ["part", "p50 µs", "ATen calls", "of which matmul"]
    if before:
        header += ["before p50 µs", "before ATen calls", "before / now"]
    return table(header, rows), numbers


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls")
    parser.add_argument("--save", type=Path, help="write this run's numbers (JSON) here")
    parser.add_argument("--compare", type=Path, help="a --save of an earlier run: the baseline")
    args = parser.parse_args(argv)
    sizes = QUICK if args.quick else FULL
    before: dict[str, Any] = json.loads(args.compare.read_text()) if args.compare else {}
    set_torch_threads(1)
    started = time.perf_counter()
    now = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    command = " ".join(["python bench/dynamics.py", *(argv if argv is not None else sys.argv[1:])])
    print(f"# Dynamics model benchmark ({'quick' if args.quick else 'full'})\n")
    print(f"- date: {now}")
    print(f"- machine: {machine()}")
    print(f"- load average at start (1/5/15 min): {os.getloadavg()}")
    print(f"- command: {command}")
    print(f"- model: {WEIGHTS} (float32), 1 thread")
    if before:
        print(f"- baseline: {args.compare} ({before.get('date')}; {before.get('machine')})")
    model = load_dynamics(WEIGHTS)
    model.warm_up()

    print("\nRunning latency ...", flush=True)
    latency, latency_numbers = latency_section(model, sizes, before)
    parts, parts_numbers = parts_section(model, sizes, before)

    print("\n## (a) Latency of DynamicsModel.predict, 1 thread\n")
    print(latency)
    print(
        f"\np50/p90 over {sizes.calls} calls for B = 1 ({sizes.calls} / B, at least "
        f"{sizes.min_calls}, for larger B), cycling through {sizes.batches} batches. 'ATen "
        f"calls': operators dispatched by one call (torch profiler, nested ones included). "
        f"'other load': CPU use of other processes while timing, cores."
    )
    print("\n## (b) Parts of one call, one 4-object scene, 1 thread\n")
    print(parts)
    print(
        "\nEach part timed alone under torch.inference_mode(), on the same inputs, so with warm "
        "caches: their sum is below (a)'s p50, where the network's 3.9 MB of weights pass "
        "through the caches between the encodings."
    )
    print("\n## (c) Target\n")
    p50 = latency_numbers[case_key(1, 4)]["p50_s"]
    print(
        table(
            ["target", "measured", "target value", "measured / target", "met"],
            [
                [
                    "p50 latency, one 4-object scene, 1 thread",
                    f"{1e3 * p50:.3f} ms",
                    f"≤ {1e3 * TARGET_LATENCY_S:.1f} ms",
                    f"{p50 / TARGET_LATENCY_S:.2f}×",
                    "yes" if p50 <= TARGET_LATENCY_S and math.isfinite(p50) else "no",
                ]
            ],
        )
    )
    if args.save:
        args.save.write_text(
            json.dumps(
                {
                    "date": now,
                    "machine": machine(),
                    "latency": latency_numbers,
                    "parts": parts_numbers,
                },
                indent=1,
            )
        )
        print(f"\nNumbers written to {args.save}")
    print(f"\nLoad average at end: {os.getloadavg()}; total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
