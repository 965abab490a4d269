"""``marepo jobs list|logs|stop``: the Ray Jobs of a cluster."""

from __future__ import annotations

import sys
import time

from orchestration.cli_args import HelpFormatter, add_address_arg, jobs_address, user_errors


def register(subparsers) -> None:
    parser = subparsers.add_parser("jobs", help="list, follow or stop submitted pipeline jobs",
                                   formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="jobs_command", metavar="ACTION", required=True)
    lst = sub.add_parser("list", help="the cluster's submitted jobs, newest first", formatter_class=HelpFormatter)
    add_address_arg(lst)
    lst.add_argument("--run", default=None, help="only jobs of this run name")
    lst.set_defaults(func=_list)
    logs = sub.add_parser("logs", help="print (or follow) a job's log", formatter_class=HelpFormatter)
    logs.add_argument("id", help="submission id")
    add_address_arg(logs)
    logs.add_argument("--follow", action="store_true", help="stream until the job ends")
    logs.set_defaults(func=_logs)
    stop = sub.add_parser("stop", help="stop a running job", formatter_class=HelpFormatter)
    stop.add_argument("id", help="submission id")
    add_address_arg(stop)
    stop.set_defaults(func=_stop)


def _when(ts_ms: int | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ts_ms / 1000)) if ts_ms else "-"


def _list(args) -> int:
    # Imported when the command runs, not for --help: orchestration.jobs loads Ray and every stage's config.
    from orchestration import jobs
    args.address = jobs_address(args.address)
    with user_errors(jobs.JobsError):
        rows = jobs.list_jobs(args.address, args.run)
    if not rows:
        print("no submitted jobs" + (f" for run '{args.run}'" if args.run else ""))
        return 0
    width = max(len(r.submission_id) for r in rows)
    print(f"{'SUBMISSION ID':<{width}}  {'STATUS':<9}  {'RUN':<16}  {'ATTEMPT':<7}  {'STARTED (UTC)':<19}  "
          f"{'ENDED (UTC)':<19}  MESSAGE")
    for r in rows:
        print(f"{r.submission_id:<{width}}  {r.status:<9}  {r.run:<16}  {r.attempt:<7}  {_when(r.start_time):<19}  "
              f"{_when(r.end_time):<19}  {r.message}")
    return 0


def _logs(args) -> int:
    from orchestration import jobs  # as in _list
    args.address = jobs_address(args.address)
    with user_errors(jobs.JobsError):
        if args.follow:
            status = jobs.follow_logs(args.address, args.id, sys.stdout.write)
            print(f"{args.id}: {status}")
            return 0 if status == "SUCCEEDED" else 1
        sys.stdout.write(jobs.job_logs(args.address, args.id))
    return 0


def _stop(args) -> int:
    from orchestration import jobs  # as in _list
    args.address = jobs_address(args.address)
    with user_errors(jobs.JobsError):
        stopped = jobs.stop_job(args.address, args.id)
        status = jobs.job_status(args.address, args.id)
    print(f"{args.id}: {'stop requested' if stopped else 'already ended'} (status {status})")
    return 0
