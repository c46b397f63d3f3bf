"""The ``sqpd`` command line.

Sub-commands import their heavy dependencies (torch, mujoco, fastapi) only when they run, so
``sqpd data ...`` works on an install without torch.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from sqpd import __version__
from sqpd.client.sim.cli import add_data_commands

if TYPE_CHECKING:
    from sqpd.models.repulsion import RepulsionConfig

#: The models bundled with the package (as :data:`sqpd.service.loading.BUNDLED`, without
#: importing torch to build the parser).
BUNDLED_MODELS = Path(__file__).resolve().parent.parent / "models" / "weights"

Handler = Callable[[argparse.Namespace], int]
#: The sections of ``sqpd eval``, in the order they run.
EVAL_SECTIONS = ("gt", "r", "steps", "figures")


def _run_demo(args: argparse.Namespace) -> int:
    if args.repulsion_only:
        from sqpd.service.demo.repulsion_only import run_repulsion_demo

        return run_repulsion_demo(
            scenes=args.scenes, objects=args.objects, seed=args.seed, out=args.json
        )
    from pathlib import Path

    from sqpd.client.http import SqpdError
    from sqpd.service.demo.rerun import MissingExtraError
    from sqpd.service.demo.run import DemoOptions, run_gt_demo
    from sqpd.service.inprocess import ServiceStartError

    options = DemoOptions(
        scenes=args.scenes, seed=args.seed,
        models=Path(args.models) if args.models is not None else None,
        out_dir=Path(args.out), json_path=Path(args.json) if args.json is not None else None,
        rerun_path=Path(args.rerun) if args.rerun is not None else None,
        url=args.url, token=args.token, zenoh_connect=tuple(args.zenoh_connect or ()),
        zenoh_mode=args.zenoh_mode, zenoh_prefix=args.zenoh_prefix,
    )  # fmt: skip
    try:
        return run_gt_demo(options)
    except SqpdError as exc:
        service = args.url or ", ".join(args.zenoh_connect or ()) or "the in-process service"
        print(f"sqpd demo: error from {service}: {exc}", file=sys.stderr)
    except (MissingExtraError, ServiceStartError) as exc:
        print(f"sqpd demo: error: {exc}", file=sys.stderr)
    return 2


def _add_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = sub.add_parser(
        "demo",
        help="predict live MuJoCo pushes through the service (in-process on the bundled models, "
        "or --url / --zenoh-connect), with and without repulsion; a table and a PNG per scene",
        description="Simulate pushes in MuJoCo, predict them through the service (GT path), "
        "print position error, orientation error and penetration ratio without and with "
        "repulsion against the simulated truth, and write one PNG per scene (four views from "
        "above: before, predicted without repulsion, predicted with repulsion, truth).",
    )
    demo.add_argument("--scenes", type=int, default=24, help="number of scenes (default 24)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the simulated scenes")
    demo.add_argument(
        "--models", default=None, metavar="DIR",
        help="models folder of the in-process service (default: the bundled models)",
    )  # fmt: skip
    demo.add_argument(
        "--out", default=".", metavar="DIR",
        help="folder for the PNGs sqpd_demo_scene_NNN.png (default: the current folder)",
    )  # fmt: skip
    demo.add_argument("--json", default=None, metavar="FILE", help="also write the table as JSON")
    demo.add_argument(
        "--rerun", default=None, metavar="FILE.rrd",
        help="also write clouds, shapes and poses for the rerun viewer (extra 'viz')",
    )  # fmt: skip
    where = demo.add_mutually_exclusive_group()
    where.add_argument(
        "--url", default=None, help="a running service over HTTP (no in-process service)"
    )
    where.add_argument(
        "--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
        help="a running service over Zenoh, e.g. tcp/127.0.0.1:7447; repeatable",
    )  # fmt: skip
    demo.add_argument("--token", default=None, help="bearer token for --url")
    demo.add_argument(
        "--zenoh-mode", choices=("peer", "client"), default="peer",
        help="peer: connect to the service's listener (default); client: to a router",
    )  # fmt: skip
    demo.add_argument("--zenoh-prefix", default="sqpd/v1", help="the service's Zenoh key prefix")
    demo.add_argument(
        "--repulsion-only", action="store_true",
        help="repulse random penetrating scenes instead (no network, no simulator, no service)",
    )  # fmt: skip
    demo.add_argument("--objects", type=int, default=4, help="objects per scene (repulsion-only)")
    demo.set_defaults(handler=_run_demo)


def _run_import_official(args: argparse.Namespace) -> int:
    import shlex

    from sqpd.models.official_import import import_official

    command = shlex.join(["sqpd", "models", "import-official", str(args.path), "--out", args.out])
    tensors, sidecar = import_official(args.path, args.out, name=args.name, command=command)
    print(f"wrote {tensors} and {sidecar}")
    return 0


def _add_models(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    models = sub.add_parser("models", help="manage model checkpoints")
    models_sub = models.add_subparsers(dest="models_command", required=True)
    imp = models_sub.add_parser(
        "import-official",
        help="convert the released SQPD-Net 2D motion checkpoint (.pkl) into our format",
    )
    imp.add_argument("path", help="official motion_2d_model_best.pkl (read weights-only)")
    imp.add_argument("--out", required=True, help="folder for NAME.safetensors + NAME.json")
    imp.add_argument("--name", default="dynamics", help="checkpoint name (default: dynamics)")
    imp.set_defaults(handler=_run_import_official)
    copy = models_sub.add_parser(
        "copy", help="copy a checkpoint under another name (e.g. a run's best into models/weights)"
    )
    copy.add_argument("source", help="checkpoint NAME (without suffix)")
    copy.add_argument("destination", help="new checkpoint NAME (without suffix)")
    copy.add_argument("--note", default=None, help="a note recorded in the sidecar")
    copy.set_defaults(handler=_run_copy_checkpoint)


def _run_copy_checkpoint(args: argparse.Namespace) -> int:
    from sqpd.models.checkpoints import copy_checkpoint

    tensors, sidecar = copy_checkpoint(args.source, args.destination, note=args.note)
    print(f"wrote {tensors} and {sidecar}")
    return 0


def _run_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from sqpd.service.app import create_app
    from sqpd.service.settings import Settings

    flags = {
        "host": args.host,
        "port": args.port,
        "models_dir": args.models,
        "zenoh_mode": args.zenoh_mode,
        "zenoh_listen": args.zenoh_listen,
        "zenoh_connect": args.zenoh_connect,
        "zenoh_prefix": args.zenoh_prefix,
        "max_batch_size": args.max_batch_size,
        "max_delay_ms": args.max_delay_ms,
        "torch_threads": args.torch_threads,
    }
    overrides: dict[str, object] = {k: v for k, v in flags.items() if v is not None}
    if args.no_zenoh:
        overrides["zenoh_enabled"] = False
    settings = Settings(**overrides)  # type: ignore[arg-type]
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        access_log=False,
    )
    return 0


def _add_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = sub.add_parser(
        "serve",
        help="serve predict/repulse/recognize/rollout over HTTP and Zenoh (settings: SQPD_*)",
    )
    serve.add_argument("--host", default=None, help="HTTP bind address (SQPD_HOST)")
    serve.add_argument("--port", type=int, default=None, help="HTTP port (SQPD_PORT)")
    serve.add_argument("--models", default=None, metavar="DIR", help="checkpoint folder")
    serve.add_argument("--zenoh-mode", choices=("peer", "client"), default=None)
    serve.add_argument(
        "--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh listen endpoint, repeatable (peer mode; default tcp/127.0.0.1:7447)",
    )  # fmt: skip
    serve.add_argument(
        "--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
        help="Zenoh connect endpoint, repeatable (the router in client mode)",
    )  # fmt: skip
    serve.add_argument("--zenoh-prefix", default=None, help="key prefix (default sqpd/v1)")
    serve.add_argument("--no-zenoh", action="store_true", help="HTTP only")
    serve.add_argument("--max-batch-size", type=int, default=None)
    serve.add_argument("--max-delay-ms", type=float, default=None)
    serve.add_argument("--torch-threads", type=int, default=None)
    serve.add_argument("--log-level", default="info")
    serve.set_defaults(handler=_run_serve)


def _run_train(args: argparse.Namespace) -> int:
    import shlex

    command = shlex.join(["sqpd", *args.argv])
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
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


def _add_train(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    train.add_argument("--max-val", type=int, default=None, help="cap on validation scenes")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    train.add_argument("--max-train", type=int, default=None, help="cap on training scenes")
    train.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    train.add_argument("--stop-after", type=int, default=None, help="epochs in this invocation")
    train.add_argument("--orientation-loss", default="cosine", choices=("cosine", "squared_cosine"))
    train.add_argument("--orientation-weight", type=float, default=0.005, help="alpha")
    train.add_argument("--length-scale", type=float, default=10.0, help="input length scale")
    train.add_argument("--dynamics", default=None, help="dynamics checkpoint (for repulsion)")
    train.set_defaults(handler=_run_train)


def _run_eval(args: argparse.Namespace) -> int:
    import shlex

    from sqpd.models.checkpoints import load_repulsion_config
    from sqpd.models.evaluation.gt_path import write_report
    from sqpd.models.repulsion import RepulsionConfig

    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - set(EVAL_SECTIONS))
    if unknown or not sections:
        raise ValueError(f"--sections: unknown {unknown}; choose from {', '.join(EVAL_SECTIONS)}")
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    models = Path(args.models)
    dynamics = args.dynamics or str(models / "dynamics")
    repulsion_path = args.repulsion or (
        str(models / "repulsion") if (models / "repulsion.json").exists() else None
    )
    repulsion = load_repulsion_config(repulsion_path) if repulsion_path else RepulsionConfig()
    command = shlex.join(["sqpd", *args.argv])
    out = Path(args.out)
    if "gt" in sections:
        from sqpd.models.evaluation.gt_path import evaluate_gt_path

        result = evaluate_gt_path(args.data, dynamics, repulsion, args.official, args.limit)
        write_report(result, out, command)
        print(result["markdown"])
    if {"r", "steps", "figures"} & set(sections):
        _run_eval_models(args, sections, models, dynamics, repulsion, command, out)
    print(f"wrote {out}")
    return 0


def _run_eval_models(
    args: argparse.Namespace,
    sections: list[str],
    models: Path,
    dynamics: str,
    repulsion: RepulsionConfig,
    command: str,
    out: Path,
) -> None:
    from sqpd.models.checkpoints import load_dynamics, load_recognition, load_segmentation
    from sqpd.models.evaluation.report import section, write_sections
    from sqpd.models.pipeline import GTPipeline, RPipeline
    from sqpd.models.segmenters import make_segmenter

    gt = GTPipeline(load_dynamics(dynamics), repulsion)
    segmentation_path = args.segmentation or str(models / "segmentation")
    recognition = load_recognition(args.recognition or str(models / "recognition"))
    segmentation = load_segmentation(segmentation_path)
    segmenters = tuple(s.strip() for s in args.segmenters.split(",") if s.strip())
    if "r" in sections:
        from sqpd.models.evaluation.r_path import evaluate_r_path

        r = evaluate_r_path(args.data, gt, segmentation, recognition, segmenters, args.r_limit)
        notes = (
            f"Test split: {r['scenes']} clean pushes with 2–4 objects, segmented from the "
            "camera cloud before the push. Seconds per segmenter (segmentation, recognition, "
            f"prediction, metrics): {', '.join(f'{k} {v:.0f}' for k, v in r['seconds'].items())}."
        )
        write_sections(out, [section("r_path", command, r["markdown"], r["json"], notes)])
        print(r["markdown"])
    if "steps" in sections:
        from sqpd.models.evaluation.multistep import evaluate_multistep

        r_path = RPipeline(make_segmenter(args.default_segmenter, segmentation), recognition, gt)
        m = evaluate_multistep(args.data, gt, args.steps, r_path, args.limit)
        notes = (
            f"{m['sequences']} sequences of {args.steps} clean pushes (objects: "
            f"{m['object_counts']}); each cell is without / with repulsion, the prediction fed "
            f"back each step. R path: segmenter `{args.default_segmenter}`, objects recognised "
            "once from the first cloud; flow error from the scene before push 1 to the truth "
            "after push k."
        )
        write_sections(out, [section("multistep", command, m["markdown"], m["json"], notes)])
        print(m["markdown"])
    if "figures" in sections:
        from sqpd.models.evaluation.figures import figure_4_6, figure_4_7, figures_section

        default = out.parent / "evaluation_figures"
        folder = Path(args.figures) if args.figures is not None else default
        rendered = [
            figure_4_6(args.data, gt, folder, limit=args.limit),
            figure_4_7(args.data, gt, segmentation, recognition, folder, limit=args.r_limit),
        ]
        markdown, data = figures_section(rendered, out)
        notes = (
            "Figure 4.6 chooses among the GT section's test scenes (`--limit`), Figure 4.7 "
            "among the R-path section's (`--r-limit`)."
        )
        write_sections(out, [section("figures", command, markdown, data, notes)])
        for figure in rendered:
            print(f"wrote {figure.path}")


def _add_eval(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    ev = sub.add_parser("eval", help="evaluate the models on the test split (thesis tables)")
    ev.add_argument("--data", default="data/push", help="dataset folder")
    ev.add_argument("--models", default=str(BUNDLED_MODELS), help="models folder")
    ev.add_argument("--dynamics", default=None, help="dynamics checkpoint (default: in --models)")
    ev.add_argument("--repulsion", default=None, help="repulsion checkpoint with the learned beta")
    ev.add_argument("--segmentation", default=None, help="segmentation checkpoint")
    ev.add_argument("--recognition", default=None, help="recognition checkpoint")
    ev.add_argument("--official", default=None, help="imported official dynamics checkpoint")
    ev.add_argument(
        "--sections", default=",".join(EVAL_SECTIONS),
        help="comma list of gt, r (R path), steps (multi-step), figures (Figures 4.6 and 4.7)",
    )  # fmt: skip
    ev.add_argument(
        "--figures", default=None, metavar="DIR",
        help="folder of figure_4_6.png and figure_4_7.png (default: evaluation_figures/ "
        "beside --out)",
    )  # fmt: skip
    ev.add_argument(
        "--segmenters", default="ground-truth,learned,refined,euclidean",
        help="segmenters of the R-path section",
    )  # fmt: skip
    ev.add_argument("--default-segmenter", default="euclidean", help="segmenter of the R path "
                    "in the multi-step section")  # fmt: skip
    ev.add_argument("--steps", type=int, default=5, help="pushes per sequence (multi-step)")
    ev.add_argument("--out", default="models/EVALUATION.md", help="Markdown report (+ .json)")
    ev.add_argument("--limit", type=int, default=None, help="at most this many scenes / sequences")
    ev.add_argument("--r-limit", type=int, default=None, help="at most this many R-path scenes")
    ev.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ev.set_defaults(handler=_run_eval)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sqpd", description=__doc__)
    parser.add_argument("--version", action="version", version=f"sqpd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    add_data_commands(sub)
    _add_models(sub)
    _add_serve(sub)
    _add_train(sub)
    _add_eval(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    arguments = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(arguments)
    args.argv = arguments
    handler: Handler = args.handler
    try:
        return handler(args)
    except (ValueError, FileNotFoundError, PermissionError) as exc:
        print(f"sqpd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
