"""``sqpd train dynamics|repulsion|segmentation|recognition``: train a network.

torch is imported only when the command runs, so building the parser needs no torch.
"""

from __future__ import annotations

import argparse


def _run_train(args: argparse.Namespace) -> int:
    import shlex

    command = shlex.join(["sqpd", *args.argv])
    if args.threads is not None:
        from sqpd.models.threads import set_torch_threads

        set_torch_threads(args.threads)
    if args.network in ("segmentation", "recognition"):
        return _run_train_point_network(args, command)
    epochs = 60 if args.epochs is None else args.epochs
    if args.network == "dynamics":
        from sqpd.models.training.dynamics import DynamicsTrainConfig, train_dynamics

        config = DynamicsTrainConfig(
            data=args.data, out=args.out, epochs=epochs,
            batch_size=256 if args.batch_size is None else args.batch_size,
            lr=1e-3 if args.lr is None else args.lr, seed=args.seed, device=args.device,
            max_train=args.max_train,
            stop_after=args.stop_after, orientation_loss=args.orientation_loss,
            orientation_weight=args.orientation_weight, length_scale=args.length_scale,
            contact_features=args.contact_features, input_noise=args.input_noise,
            rollout_weight=args.rollout_weight, init=args.init,
        )  # fmt: skip
        best = train_dynamics(config, command=command)
        print(f"best checkpoint: {best}")
        return 0
    if args.network == "repulsion":
        from sqpd.models.training.repulsion import RepulsionTrainConfig, train_repulsion

        if args.dynamics is None:
            raise ValueError("--dynamics CHECKPOINT is required to train the repulsion's beta")
        rconfig = RepulsionTrainConfig(
            data=args.data, dynamics=args.dynamics, out=args.out, epochs=epochs,
            seed=args.seed,
        )  # fmt: skip
        best = train_repulsion(rconfig, command=command)
        print(f"best checkpoint: {best}")
        return 0
    raise ValueError(f"training {args.network!r} is not implemented yet")


def _run_train_point_network(args: argparse.Namespace, command: str) -> int:
    """``sqpd train segmentation|recognition``: only the flags given override the defaults."""
    flags = {
        "epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr,
        "points": args.points, "max_train": args.max_train, "max_val": args.max_val,
        "stop_after": args.stop_after,
    }  # fmt: skip
    overrides: dict[str, object] = {k: v for k, v in flags.items() if v is not None}
    common = {
        "data": args.data, "out": args.out, "preset": args.preset, "seed": args.seed,
        "device": args.device, **overrides,
    }  # fmt: skip
    if args.network == "segmentation":
        from sqpd.models.training.segmentation import SegmentationTrainConfig, train_segmentation

        best = train_segmentation(SegmentationTrainConfig(**common), command=command)
    else:
        from sqpd.models.training.recognition import RecognitionTrainConfig, train_recognition

        best = train_recognition(RecognitionTrainConfig(**common), command=command)
    print(f"best checkpoint: {best}")
    return 0


def add_train_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``train`` to the ``sqpd`` sub-commands."""
    train = sub.add_parser("train", help="train a network (seeded, resumable, progress bars)")
    train.add_argument(
        "network", choices=("dynamics", "repulsion", "segmentation", "recognition"),
        help="which network",
    )  # fmt: skip
    train.add_argument("--data", default="data/push", help="dataset folder")
    train.add_argument("--out", required=True, help="run folder (best.*, last.*, curves.jsonl)")
    train.add_argument(
        "--epochs", type=int, default=None,
        help="total epochs (default: 60 for dynamics/repulsion, 30 for segmentation/recognition)",
    )  # fmt: skip
    train.add_argument(
        "--batch-size", type=int, default=None,
        help="default: 256 dynamics, 16 segmentation (clouds), 32 recognition (objects)",
    )  # fmt: skip
    train.add_argument(
        "--lr", type=float, default=None, help="default: 1e-3 dynamics, 5e-4 point networks"
    )
    train.add_argument(
        "--points", type=int, default=None,
        help="points per cloud (segmentation, default 1024) or per object (recognition, 512)",
    )  # fmt: skip
    train.add_argument(
        "--preset", default="small", choices=("small", "default"),
        help="point-network size: small (CPU) or default (official dimensions)",
    )  # fmt: skip
    train.add_argument(
        "--max-val", type=int, default=None, help="cap on validation scenes (default: all)"
    )
    train.add_argument("--seed", type=int, default=0, help="seed of initialisation and shuffling")
    train.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="torch device")
    train.add_argument(
        "--max-train", type=int, default=None, help="cap on training scenes (default: all)"
    )
    train.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    train.add_argument(
        "--stop-after", type=int, default=None,
        help="epochs in this invocation (default: up to --epochs; a later run resumes)",
    )  # fmt: skip
    train.add_argument(
        "--orientation-loss", default="cosine", choices=("cosine", "squared_cosine"),
        help="orientation term of the dynamics loss",
    )  # fmt: skip
    train.add_argument("--orientation-weight", type=float, default=0.005, help="alpha")
    train.add_argument("--length-scale", type=float, default=10.0, help="input length scale")
    train.add_argument(
        "--contact-features", action="store_true",
        help="dynamics: feed the network gaps to the ego and the push line (dynamics_contact)",
    )  # fmt: skip
    train.add_argument(
        "--init", default=None, metavar="CHECKPOINT",
        help="dynamics: start from this checkpoint's weights (fine-tuning; default: fresh)",
    )  # fmt: skip
    train.add_argument(
        "--rollout-weight", type=float, default=0.0,
        help="dynamics: weight of the two-step (pushforward) term; needs multi-push scenes",
    )  # fmt: skip
    train.add_argument(
        "--input-noise", type=float, default=0.0,
        help="dynamics: std (m) of noise on the other objects' positions in training batches",
    )  # fmt: skip
    train.add_argument(
        "--dynamics", default=None,
        help="dynamics checkpoint (default: none; required to train repulsion)",
    )  # fmt: skip
    train.set_defaults(handler=_run_train)
