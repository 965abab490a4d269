"""``marepo preflight CONFIG``: check inputs, storage, MLflow and placement; print the plan (nothing is run)."""

from __future__ import annotations

import sys

from orchestration.cli_args import HelpFormatter, add_config_args, add_service_args, apply_service_args
from pipelines.store.run_config import STAGES


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "preflight", help="check that a run can work (inputs, storage, MLflow, placement) and print its plan",
        formatter_class=HelpFormatter,
        description="Checks every input (encoder format, datasets and their scene counts, evaluation "
                    "datasets), that storage is writable and MLflow answers, and that the cluster the driver "
                    "joins (or this machine, for a local Ray) can place every stage's request. Prints the plan "
                    "and exits 1 with every problem named. `marepo run` and `marepo submit` run it first.")
    add_config_args(parser)
    parser.add_argument("--stages", default=",".join(STAGES), help="comma-separated stages to plan")
    add_service_args(parser)
    parser.add_argument("--ray-address", metavar="ADDR", default=None,
                        help="the cluster to check placement on (default: $RAY_ADDRESS, else ray.address, else "
                             "this machine as a local Ray)")
    parser.add_argument("--plan-only", action="store_true",
                        help="check the inputs and storage and print each stage's units and request, without "
                             "contacting MLflow or Ray (e.g. before the cluster exists)")
    parser.set_defaults(func=_preflight)


def _preflight(args) -> int:
    from orchestration.commands.run_cmd import parse_stages
    from orchestration.preflight import plan_lines, preflight, stage_requests
    from pipelines.config import load_config
    cfg = load_config(args.config, args.overrides)
    apply_service_args(cfg, args)
    stages = parse_stages(args.stages)
    report = preflight(cfg, stages, cluster=not args.plan_only)
    if args.plan_only and report.ok:
        requests = stage_requests(cfg, len(report.inputs.train_scenes), len(report.inputs.eval_scenes), stages)
        report.plan += plan_lines(cfg, requests, nodes=[])
    sys.stdout.write(report.text())
    return 0 if report.ok else 1
