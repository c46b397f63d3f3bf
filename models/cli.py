"""``sqpd models import-official``, ``copy`` and ``provenance``: checkpoint management.

torch is imported only when a command runs, so building the parser needs no torch.
"""

from __future__ import annotations

import argparse


def _run_import_official(args: argparse.Namespace) -> int:
    import shlex

    from sqpd.models.official_import import import_official

    command = shlex.join(["sqpd", "models", "import-official", str(args.path), "--out", args.out])
    tensors, sidecar = import_official(args.path, args.out, name=args.name, command=command)
    print(f"wrote {tensors} and {sidecar}")
    return 0


def _run_copy_checkpoint(args: argparse.Namespace) -> int:
    from sqpd.models.checkpoints import copy_checkpoint

    tensors, sidecar = copy_checkpoint(args.source, args.destination, note=args.note)
    print(f"wrote {tensors} and {sidecar}")
    return 0


def _run_provenance(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sqpd.models import BUNDLED_WEIGHTS
    from sqpd.models.provenance import provenance_block, update_readme

    folder = Path(args.models) if args.models else BUNDLED_WEIGHTS
    if args.update is None:
        print(provenance_block(folder))
        return 0
    changed = update_readme(Path(args.update), folder)
    print(f"{args.update}: provenance block {'updated' if changed else 'unchanged'}")
    return 0


def add_models_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``models import-official``, ``copy`` and ``provenance`` to the ``sqpd``
    sub-commands."""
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
    copy.add_argument("--note", default=None, help="a note recorded in the sidecar (default: none)")
    copy.set_defaults(handler=_run_copy_checkpoint)
    prov = models_sub.add_parser(
        "provenance",
        help="the training commands the checkpoints' sidecars record, as the README's block",
    )
    prov.add_argument("--models", default=None, metavar="DIR",
                      help="checkpoint folder (default: the bundled models/weights)")  # fmt: skip
    prov.add_argument("--update", default=None, metavar="README",
                      help="rewrite the block in this file instead of printing it "
                      "(default: print)")  # fmt: skip
    prov.set_defaults(handler=_run_provenance)
