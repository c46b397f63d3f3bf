"""How far float32 rounding alone moves a dynamics training run, in one process.

Run: ``python bench/training_rounding.py [--quick]`` (default: 3 000 training scenes of
``data/push``, 12 epochs; ``--quick``: 500 scenes, 2 epochs).

The loop of ``sqpd train dynamics`` (AdamW, the cosine schedule, batches of 256, seed 0),
written out so that each batch's gradient can be computed in several mathematically equal
ways: over the whole batch (what one process does); as the sum of its two interleaved halves
(what two ``torchrun`` processes do); over the batch in reverse sample order. Each in float32
and in float64. Prints the validation position error (cm) after every epoch for each way and
the ratio of the last epoch to the whole-batch float32 run.

In float64 the ways agree to the printed digits: data-parallel training is the same
computation. In float32 they part early and stay on different curves; that is the spread a
two-process run must be judged against (``bench/torchrun_parity.py`` runs the real thing).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

if __package__ in (None, ""):  # run as a script: make ``bench`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sqpd.models.nets.dynamics import DynamicsConfig, DynamicsNetwork
from sqpd.models.threads import set_torch_threads
from sqpd.models.training.common import cosine_lr
from sqpd.models.training.dynamics import (
    DynamicsTrainConfig,
    EncodedSplit,
    encode_split,
    evaluate,
    training_loss,
)

WAYS = ("whole batch", "two halves", "reversed order")


def train(
    config: DynamicsTrainConfig, train_split: EncodedSplit, val: EncodedSplit, way: str,
    dtype: torch.dtype,
) -> list[float]:  # fmt: skip
    """Validation position error (cm) after each epoch of one run."""
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    network = DynamicsNetwork(DynamicsConfig(length_scale=config.length_scale)).to(dtype)
    optimizer = torch.optim.AdamW(
        network.parameters(), lr=config.lr, weight_decay=config.weight_decay
    )
    keep = train_split.inputs.ego_mask
    x = train_split.inputs.x[keep].to(dtype)
    a = train_split.inputs.a[keep].to(dtype)
    y = train_split.targets[keep].to(dtype)
    errors = []
    for epoch in range(config.epochs):
        for group in optimizer.param_groups:
            group["lr"] = cosine_lr(config.lr, epoch, config.epochs)
        network.train()
        order = torch.randperm(len(x), generator=generator)
        for k in range(math.ceil(len(x) / config.batch_size)):
            batch = order[k * config.batch_size : (k + 1) * config.batch_size]
            parts = {"whole batch": [batch], "two halves": [batch[0::2], batch[1::2]],
                     "reversed order": [batch.flip(0)]}[way]  # fmt: skip
            gradients: list[torch.Tensor] | None = None
            for part in parts:
                network.zero_grad(set_to_none=True)
                loss = training_loss(network(x[part], a[part]), y[part], config)
                torch.autograd.backward(loss * (len(part) / len(batch)))
                grads = [p.grad.clone() for p in network.parameters() if p.grad is not None]
                gradients = grads if gradients is None else [
                    g + h for g, h in zip(gradients, grads, strict=True)
                ]  # fmt: skip
            for parameter, gradient in zip(network.parameters(), gradients or [], strict=True):
                parameter.grad = gradient
            optimizer.step()
        network.float()
        errors.append(evaluate(network, val, "cpu")["position_error_cm"])
        network.to(dtype)
    return errors


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="500 scenes, 2 epochs")
    parser.add_argument("--data", default="data/push", help="dataset folder")
    parser.add_argument("--max-train", type=int, default=None, help="training scenes (3000)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs (12)")
    args = parser.parse_args(argv)
    set_torch_threads(1)
    scenes = args.max_train or (500 if args.quick else 3000)
    epochs = args.epochs or (2 if args.quick else 12)
    config = DynamicsTrainConfig(data=args.data, out="-", epochs=epochs, max_train=scenes)
    train_split, val = encode_split(args.data, "train", scenes), encode_split(args.data, "val")
    print(f"{scenes} training scenes of {args.data}, {epochs} epochs, 1 thread\n")
    print("| way | dtype | " + " | ".join(f"epoch {e + 1}" for e in range(epochs))
          + " | last ÷ whole batch float32 |")  # fmt: skip
    print("|---|---|" + "---|" * epochs + "---|")
    baseline = None
    for dtype in (torch.float32, torch.float64):
        for way in WAYS:
            errors = train(config, train_split, val, way, dtype)
            baseline = errors[-1] if baseline is None else baseline
            cells = " | ".join(f"{e:.4f}" for e in errors)
            name = str(dtype).removeprefix("torch.")
            print(f"| {way} | {name} | {cells} | {errors[-1] / baseline:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
