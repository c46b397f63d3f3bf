"""``sqpd eval``: evaluate the models on the test split and write the thesis tables.

torch is imported only when the command runs, so building the parser needs no torch.
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path
from typing import TYPE_CHECKING

from sqpd.client.schema import DEFAULT_SEGMENTER
from sqpd.models import BUNDLED_WEIGHTS

if TYPE_CHECKING:
    from sqpd.client.sim.resimulate import ResimulationConfig
    from sqpd.models.nets.recognition import RecognitionNetwork
    from sqpd.models.nets.segmentation import SegmentationNetwork
    from sqpd.models.pipeline import GTPipeline
    from sqpd.models.repulsion import RepulsionConfig

#: The models bundled with the package (``models/weights``), found without importing torch.

#: The sections of ``sqpd eval``, in the order they run.
EVAL_SECTIONS = (
    "gt", "many", "fresh", "bullet", "ablation", "r", "segmentation", "steps", "loop",
    "figures", "plan",
)  # fmt: skip
#: GT-path sections: section → (report key, the argument naming its dataset).
GT_SECTIONS = {
    "gt": ("gt", "data"),
    "many": ("gt_many", "many_data"),
    "fresh": ("gt_fresh", "fresh_data"),
    "bullet": ("gt_bullet", "bullet_data"),
}


def _run_eval(args: argparse.Namespace) -> int:
    import shlex

    from sqpd.models.checkpoints import load_repulsion_config
    from sqpd.models.repulsion import RepulsionConfig

    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - set(EVAL_SECTIONS))
    if unknown or not sections:
        raise ValueError(f"--sections: unknown {unknown}; choose from {', '.join(EVAL_SECTIONS)}")
    if args.threads is not None:
        from sqpd.models.threads import set_torch_threads

        set_torch_threads(args.threads)
    models = Path(args.models)
    dynamics = args.dynamics or str(models / "dynamics")
    repulsion_path = args.repulsion or (
        str(models / "repulsion") if (models / "repulsion.json").exists() else None
    )
    repulsion = load_repulsion_config(repulsion_path) if repulsion_path else RepulsionConfig()
    command = shlex.join(["sqpd", *args.argv])
    out = Path(args.out)
    thesis = args.thesis_dynamics
    if thesis is None and (BUNDLED_WEIGHTS / "thesis" / "dynamics.json").exists():
        thesis = str(BUNDLED_WEIGHTS / "thesis" / "dynamics")
    resimulation = None
    if args.ray is not None and not (args.resim_draws > 0 and set(GT_SECTIONS) & set(sections)):
        raise ValueError(
            "--ray spreads the re-simulation row of the GT sections: name one of "
            f"{', '.join(GT_SECTIONS)} in --sections and keep --resim-draws above 0"
        )
    if args.resim_draws > 0 and set(GT_SECTIONS) & set(sections):
        from sqpd.client.sim.resimulate import ResimulationConfig

        resimulation = ResimulationConfig(
            draws=args.resim_draws, workers=args.resim_workers, ray=args.ray
        )
    with contextlib.ExitStack() as cluster:
        if args.ray is not None:  # one cluster for every GT section
            from sqpd.client.sim.ray_cluster import ray_cluster

            cluster.enter_context(ray_cluster(args.ray))
        _run_gt_sections(args, sections, dynamics, repulsion, thesis, resimulation, command, out)
    if "ablation" in sections:
        from sqpd.models.evaluation.ablation import evaluate_ablation

        ablation = evaluate_ablation(args.fresh_data, Path(args.ablation), args.limit)
        from sqpd.models.evaluation.report import section, write_sections

        write_sections(
            out,
            [section("ablation", command, ablation["markdown"],
                     ablation["json"], ablation["notes"])],
        )  # fmt: skip
        print(ablation["markdown"])
    if {"r", "segmentation", "steps", "loop", "figures"} & set(sections):
        _run_eval_models(args, sections, models, dynamics, repulsion, command, out)
    if "plan" in sections:
        from sqpd.models.evaluation.planning import run_plan_section

        run_plan_section(args, dynamics, repulsion, command, out)
    print(f"wrote {out}")
    return 0


def _run_gt_sections(
    args: argparse.Namespace,
    sections: list[str],
    dynamics: str,
    repulsion: RepulsionConfig,
    thesis: str | None,
    resimulation: ResimulationConfig | None,
    command: str,
    out: Path,
) -> None:
    from sqpd.models.evaluation.gt_path import evaluate_gt_path, write_report

    for name, (key, data_arg) in GT_SECTIONS.items():
        if name not in sections:
            continue
        result = evaluate_gt_path(
            getattr(args, data_arg), dynamics, repulsion, args.official, args.limit,
            thesis=thesis if thesis != dynamics else None, resimulation=resimulation,
        )  # fmt: skip
        write_report(result, out, command, key=key)
        print(result["markdown"])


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
    if "segmentation" in sections:
        _run_eval_segmentation(args, recognition, segmentation, command, out)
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
    if "loop" in sections:
        _run_eval_loop(args, gt, recognition, segmentation, command, out)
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


def _run_eval_segmentation(
    args: argparse.Namespace,
    recognition: RecognitionNetwork,
    segmentation: SegmentationNetwork,
    command: str,
    out: Path,
) -> None:
    from sqpd.models.evaluation.report import section, write_sections
    from sqpd.models.evaluation.segmentation import evaluate_segmentation

    datasets = [
        ("Fresh sizes, test split, before the push (placed 5 mm apart)", args.fresh_data,
         "test", "before"),
        ("Fresh sizes, test split, after the push", args.fresh_data, "test", "after"),
        ("Packed placements (gaps 0-2 mm), test split, before the push", args.packed_data,
         "test", "before"),
    ]  # fmt: skip
    names = tuple(s.strip() for s in args.segmentation_segmenters.split(",") if s.strip())
    result = evaluate_segmentation(datasets, recognition, segmentation, names, args.r_limit)
    notes = (
        "Each cloud (2048 points, table removed) segmented, each segment recognised; a true "
        "object is one with at least 50 points in the cloud (hidden objects are left out). "
        "Too few: fewer segments than objects (objects merged). Centre error: horizontal, "
        "over the row's objects, an object matched to no segment counting as infinite. "
        f"ms / cloud: segmentation only, on {args.threads or 'default'} thread(s), the whole "
        "dataset's mean. Packed data: `sqpd data generate data/packed --packed --sizes fresh "
        "--objects 2,3,4,5,6 --train 0 --val 300 --test 600 --seed 3`."
    )
    write_sections(
        out, [section("segmentation", command, result["markdown"], result["json"], notes)]
    )
    print(result["markdown"])


def _run_eval_loop(
    args: argparse.Namespace,
    gt: GTPipeline,
    recognition: RecognitionNetwork,
    segmentation: SegmentationNetwork,
    command: str,
    out: Path,
) -> None:
    from sqpd.models.evaluation.closed_loop import evaluate_closed_loop
    from sqpd.models.evaluation.report import section, write_sections

    names = tuple(s.strip() for s in args.loop_segmenters.split(",") if s.strip())
    result = evaluate_closed_loop(
        args.fresh_data, gt, recognition, segmentation, names, args.steps, args.loop_limit
    )
    notes = (
        f"{result['sequences']} sequences of {args.steps} clean pushes of the fresh sizes' "
        f"sequences split (scenes by object count: {result['object_counts']}; "
        f"{result['objects']} objects visible in every cloud). Before every push the camera "
        "cloud of the scene the last push left is recognised and the push predicted with "
        "repulsion; flow error of that push against the simulation, ÷ ground truth: over the "
        "loop with the dataset's point labels at the same step. Identity kept: the objects "
        "(visible in every cloud) whose segment (IoU ≥ 0.5) continues the one of every step "
        "before; without a prior, by index in the answer. Prior: the last step's repulsed "
        "prediction (`prior` on `/v1/recognize`, `/v1/predict`)."
    )
    write_sections(
        out, [section("closed_loop", command, result["markdown"], result["json"], notes)]
    )
    print(result["markdown"])


def add_eval_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``eval`` to the ``sqpd`` sub-commands."""
    ev = sub.add_parser("eval", help="evaluate the models on the test split (thesis tables)")
    ev.add_argument("--data", default="data/push", help="dataset folder")
    ev.add_argument(
        "--many-data", default="data/many",
        help="dataset of 5- and 6-object scenes for the 'many' section (sqpd data generate "
        "data/many --train 0 --val 0 --test 400 --objects 5,6 --seed 0)",
    )  # fmt: skip
    ev.add_argument(
        "--fresh-data", default="data/fresh",
        help="dataset of fresh (continuously drawn) sizes for the 'fresh' and 'ablation' "
        "sections (see models/README.md for its command)",
    )  # fmt: skip
    ev.add_argument(
        "--bullet-data", default="data/bullet",
        help="dataset simulated by PyBullet for the 'bullet' section (sqpd data generate "
        "data/bullet --engine pybullet --sizes fresh --train 0 --val 0 --test 1200 "
        "--objects 1,2,3,4,5,6 --seed 2)",
    )  # fmt: skip
    ev.add_argument(
        "--packed-data", default="data/packed",
        help="dataset of packed placements (objects in contact) for the 'segmentation' section "
        "(sqpd data generate data/packed --packed --sizes fresh --objects 2,3,4,5,6 --train 0 "
        "--val 300 --test 600 --seed 3)",
    )  # fmt: skip
    ev.add_argument(
        "--segmentation-segmenters", default="ground-truth,euclidean,refined,contact",
        help="segmenters of the 'segmentation' section (its clouds: --r-limit per dataset)",
    )  # fmt: skip
    ev.add_argument(
        "--thesis-dynamics", default=None,
        help="dynamics network trained by the thesis protocol, a row of the GT sections "
        "(default: the bundled one in models/weights/thesis, if there)",
    )  # fmt: skip
    ev.add_argument(
        "--resim-draws", type=int, default=6,
        help="friction draws of the MuJoCo re-simulation row (0: no such row; default 6)",
    )  # fmt: skip
    ev.add_argument(
        "--resim-workers", type=int, default=2, help="processes of the re-simulation row"
    )
    ev.add_argument(
        "--ray", default=None, metavar="ADDRESS",
        help="re-simulate the GT sections' pushes as Ray tasks (extra 'ray'): local (a "
        "cluster in this process), auto or HOST:PORT; the same tables as without (default: "
        "local processes, --resim-workers)",
    )  # fmt: skip
    ev.add_argument(
        "--ablation", default="runs/ablation",
        help="folder of the ablation's training runs (one sub-folder each, with best.json)",
    )  # fmt: skip
    ev.add_argument("--models", default=str(BUNDLED_WEIGHTS), help="models folder")
    ev.add_argument("--dynamics", default=None, help="dynamics checkpoint (default: in --models)")
    ev.add_argument(
        "--repulsion", default=None,
        help="repulsion checkpoint with the learned beta (default: in --models if there, else "
        "beta's default)",
    )  # fmt: skip
    ev.add_argument(
        "--segmentation", default=None, help="segmentation checkpoint (default: in --models)"
    )
    ev.add_argument(
        "--recognition", default=None, help="recognition checkpoint (default: in --models)"
    )
    ev.add_argument(
        "--official", default=None,
        help="imported official dynamics checkpoint, evaluated beside ours (default: none)",
    )  # fmt: skip
    ev.add_argument(
        "--sections", default=",".join(s for s in EVAL_SECTIONS if s != "plan"),
        help="comma list of gt (thesis test split), many (5 and 6 objects), fresh (fresh "
        "sizes), bullet (PyBullet), ablation, r (R path), segmentation (touching objects), "
        "steps (multi-step), loop (closed loop from the camera), figures (Figures 4.6 and 4.7), "
        "plan (closed-loop push planning "
        "in MuJoCo; hours at 100 episodes, so only when named)",
    )  # fmt: skip
    ev.add_argument(
        "--plan-episodes", type=int, default=100,
        help="plan section: episodes per task and object count (the same for every policy)",
    )  # fmt: skip
    ev.add_argument("--plan-objects", default="2,3,4,5,6", help="plan section: object counts")
    ev.add_argument("--plan-tasks", default="singulate,move", help="plan section: tasks")
    ev.add_argument(
        "--plan-r-path", action="store_true",
        help="plan section: also rows perceiving the scene from the camera cloud (R path)",
    )  # fmt: skip
    ev.add_argument(
        "--plan-segmenter", default="contact",
        help="plan section: segmenter of the R-path rows (default: contact, for touching objects)",
    )  # fmt: skip
    ev.add_argument(
        "--plan-prior", choices=("prior", "none", "both"), default="prior",
        help="plan section: the R-path rows recognise each cloud against the last push's "
        "prediction (prior), from the cloud alone (none), or both rows",
    )  # fmt: skip
    ev.add_argument(
        "--plan-candidates", type=int, default=300,
        help="plan section: candidate pushes per decision (horizon 1, as the official planner)",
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
    ev.add_argument("--default-segmenter", default=DEFAULT_SEGMENTER,
                    help="segmenter of the R path in the multi-step section (the service's "
                    "default)")  # fmt: skip
    ev.add_argument("--steps", type=int, default=5,
                    help="pushes per sequence (multi-step, loop)")  # fmt: skip
    ev.add_argument(
        "--loop-segmenters", default="euclidean,contact",
        help="segmenters of the 'loop' section, each run without and with the prior",
    )  # fmt: skip
    ev.add_argument(
        "--loop-limit", type=int, default=None,
        help="at most this many sequences in the 'loop' section (default: all)",
    )  # fmt: skip
    ev.add_argument("--out", default="models/EVALUATION.md", help="Markdown report (+ .json)")
    ev.add_argument(
        "--limit", type=int, default=None,
        help="at most this many scenes / sequences (default: all)",
    )  # fmt: skip
    ev.add_argument(
        "--r-limit", type=int, default=None, help="at most this many R-path scenes (default: all)"
    )
    ev.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    ev.set_defaults(handler=_run_eval)
