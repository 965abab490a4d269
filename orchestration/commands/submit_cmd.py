"""``marepo submit CONFIG --address http://HOST:8265``: run the pipeline as a Ray Job on a cluster."""

from __future__ import annotations

import os
import sys

from orchestration.cli_args import (HelpFormatter, add_address_arg, add_config_args, add_service_args,
                                    apply_service_args, jobs_address, user_errors)


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "submit", help="submit the pipeline to a Ray cluster as a Ray Job (resubmitting resumes it)",
        formatter_class=HelpFormatter,
        description="Uploads the package (without data/runs/.venv) and runs `marepo run CONFIG` on the "
                    "cluster. The submission id is derived from the run name and config fingerprint: while "
                    "an attempt is running a resubmission reports it; after it ended a new attempt resumes "
                    "from storage. The weights the config names in weights/ are uploaded with the job. "
                    "Relative storage and dataset paths are made absolute when every node of the cluster is "
                    "on this machine (e.g. `marepo serve ray`), else refused: give such a cluster s3:// URIs "
                    "or absolute paths its nodes share.")
    add_config_args(parser)
    add_address_arg(parser)
    add_service_args(parser)
    parser.add_argument("--env", dest="env_names", action="append", default=[], metavar="NAME",
                        help="forward this environment variable's value to the job (repeatable); "
                             "credentials are better taken from the nodes' IAM role")
    parser.add_argument("--python", default="python",
                        help="Python interpreter on the cluster nodes that has the package's dependencies")
    parser.add_argument("--follow", action="store_true",
                        help="stream the job's log until it ends; exit code 0 only if it succeeded")
    parser.set_defaults(func=_submit)


def _submit(args) -> int:
    # Imported when the command runs, not for --help: they load Ray and every stage's config (torch).
    from orchestration import jobs
    from orchestration.runtime import EXPERIMENT_ENV
    from orchestration.commands.run_cmd import check_first, parse_stages
    from pipelines.config import load_config
    from pipelines.store.run_config import STAGES
    with user_errors(jobs.JobsError):
        cfg = load_config(args.config, args.overrides)
        apply_service_args(cfg, args)
        args.address = jobs_address(args.address, cfg.ray.address)
        shared = jobs.shares_filesystem(args.address)
        inputs = jobs.job_inputs(cfg, shared)
        # The checks of the job's own `marepo run` that this machine can make on what the job will read:
        # all its inputs when the cluster shares this filesystem, else object storage and uploaded weights.
        check_first(cfg, parse_stages(",".join(STAGES)), jobs.uploaded_weights_problems(cfg, inputs),
                    local_paths=shared, cluster=False)
        overrides = list(args.overrides)
        if args.mlflow_experiment or os.environ.get(EXPERIMENT_ENV):  # the job's driver has neither
            overrides.append(f"mlflow.experiment={cfg.mlflow.experiment}")
        # The tracking URI as resolved here (flag, $MLFLOW_TRACKING_URI or preset), so that the job
        # tracks where this machine would.
        result = jobs.submit(args.address, cfg, args.config, overrides, inputs,
                             mlflow_uri=cfg.mlflow.tracking_uri or None, env_names=args.env_names,
                             python=args.python)
    if result.action == "running":
        print(f"{result.submission_id}: attempt {result.attempt} of run '{cfg.run.name}' is already "
              f"{result.status}; not submitting a duplicate")
    else:
        earlier = f" (earlier attempts: {', '.join(result.previous)})" if result.previous else ""
        print(f"submitted {result.submission_id}: attempt {result.attempt} of run '{cfg.run.name}'{earlier}")
        print(f"  entrypoint: {result.entrypoint}")
        if inputs.uploaded:
            print(f"  uploaded with the job: {', '.join(inputs.uploaded)}")
    print(f"  follow: marepo jobs logs {result.submission_id} --follow --address {args.address}")
    if not args.follow:
        return 0
    status = jobs.follow_logs(args.address, result.submission_id, sys.stdout.write)
    print(f"{result.submission_id}: {status}")
    return 0 if status == "SUCCEEDED" else 1
