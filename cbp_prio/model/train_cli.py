"""``cbp-prio train``: train a CBP model on generated scenes (also under ``torchrun``)."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

from cbp_prio.model.config import LEGACY, ExperimentConfig, Fusion

HELP = "train the CBP model on generated scenes (resumable; runs under torchrun --nproc_per_node N)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's arguments.

    Args:
        parser: the subcommand's parser.
    """
    d = ExperimentConfig()
    parser.add_argument("--data", required=True, help="folder written by `cbp-prio generate`")
    parser.add_argument("--out", required=True, help="run folder (checkpoint.pt, model.pt, metrics.jsonl)")
    parser.add_argument("--resume", action="store_true", help="continue exactly from OUT/checkpoint.pt")
    parser.add_argument("--init-from", default=None, help="warm start from this model.pt (fresh optimiser/schedule)")
    parser.add_argument("--steps", type=int, default=d.train.steps)
    parser.add_argument("--batch-size", type=int, default=d.train.batch_size)
    parser.add_argument("--lr", type=float, default=d.train.learning_rate)
    parser.add_argument("--seed", type=int, default=d.train.seed)
    parser.add_argument("--threads", type=int, default=d.train.threads, help="torch threads per process (0 = default)")
    parser.add_argument("--checkpoint-every", type=int, default=d.train.checkpoint_every)
    parser.add_argument("--log-every", type=int, default=d.train.log_every)
    parser.add_argument("--fusion", choices=[f.value for f in Fusion], default=d.model.fusion.value)
    parser.add_argument("--hidden", type=int, default=d.model.hidden)
    parser.add_argument("--modes", type=int, default=d.model.num_modes)
    parser.add_argument("--overlap-weight", type=float, default=d.loss.overlap_weight)
    parser.add_argument("--overlap-alpha", type=float, default=d.loss.overlap_alpha_m2, help="overlap alpha [m^2]")
    parser.add_argument("--grad-clip", type=float, default=d.train.grad_clip)
    parser.add_argument("--warmup-steps", type=int, default=d.train.warmup_steps)
    parser.add_argument("--queries-per-scene", type=int, default=d.train.queries_per_scene)
    parser.add_argument("--ego-query-fraction", type=float, default=d.train.ego_query_fraction)
    parser.add_argument("--interacting-query-fraction", type=float, default=d.train.interacting_query_fraction)
    parser.add_argument(
        "--legacy-recipe",
        action="store_true",
        help="the earlier recipe of the Table I fusion runs (sum-over-steps NLL, absolute query encoding, "
        "one uniform query per scene, overlap 0.1, clip 5): the control for the current recipe",
    )
    parser.add_argument(
        "--stop-at-step",
        type=int,
        default=None,
        help="stop after this step (checkpoint written) although the schedule runs to --steps; --resume continues",
    )
    parser.add_argument(
        "--interventional-data", default=None, help="shard folder of counterfactual-branch scenes (kept fixed)"
    )
    parser.add_argument(
        "--interventional-fraction", type=float, default=d.train.interventional_fraction, help="share of each batch"
    )
    parser.add_argument("--control-data", default=None, help="score the evaluation controls on this folder's scenes")
    parser.add_argument("--control-scenes", type=int, default=64, help="scenes of --control-data")
    parser.add_argument("--control-counterfactuals", default=None, help="counterfactual folder scored at checkpoints")
    parser.add_argument("--max-scenes", type=int, default=None, help="use only the first scenes of the data")
    parser.add_argument("--no-progress", action="store_true")


def config_from_args(args: argparse.Namespace) -> ExperimentConfig:
    """The experiment config the arguments describe.

    Args:
        args: parsed arguments.

    Returns:
        The config.
    """
    d = ExperimentConfig()
    model, loss, train = d.model, d.loss, d.train
    if args.legacy_recipe:
        model = replace(model, **LEGACY["model"])
        loss = replace(loss, overlap_weight=0.1, **LEGACY["loss"])
        train = replace(train, grad_clip=5.0, **LEGACY["train"])
    else:
        loss = replace(loss, overlap_weight=args.overlap_weight)
        train = replace(
            train,
            grad_clip=args.grad_clip,
            queries_per_scene=args.queries_per_scene,
            ego_query_fraction=args.ego_query_fraction,
            interacting_query_fraction=args.interacting_query_fraction,
            interventional_fraction=args.interventional_fraction,
        )
    return ExperimentConfig(
        model=replace(model, fusion=Fusion(args.fusion), hidden=args.hidden, num_modes=args.modes),
        loss=replace(loss, overlap_alpha_m2=args.overlap_alpha),
        train=replace(
            train,
            warmup_steps=args.warmup_steps,
            steps=args.steps,
            batch_size=args.batch_size,
            learning_rate=args.lr,
            seed=args.seed,
            threads=args.threads,
            checkpoint_every=args.checkpoint_every,
            log_every=args.log_every,
        ),
        features=d.features,
    )


def run(args: argparse.Namespace) -> int:
    """Train and print where the model is.

    Args:
        args: parsed arguments.

    Returns:
        Exit code.
    """
    from cbp_prio.model.train import train

    path = train(
        args.data,
        args.out,
        config_from_args(args),
        resume=args.resume,
        init_from=args.init_from,
        max_scenes=args.max_scenes,
        progress=not args.no_progress,
        control_data=args.control_data,
        control_scenes=args.control_scenes,
        interventional_data=args.interventional_data,
        control_counterfactuals=args.control_counterfactuals,
        stop_at_step=args.stop_at_step,
    )
    print(json.dumps({"model": str(path)}))
    return 0
