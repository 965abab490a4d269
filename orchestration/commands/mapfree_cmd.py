"""``marepo mapfree score SUBMISSION.zip --dataset DIR``: the Map-free leaderboard's numbers for a
submission zip against a split with ground truth (val), as JSON and a table."""

from __future__ import annotations

import json
from pathlib import Path

from orchestration.cli_args import HelpFormatter, user_errors


def register(subparsers) -> None:
    parser = subparsers.add_parser("mapfree", help="Map-free benchmark tools (score a submission zip)",
                                   formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="mapfree_command", metavar="ACTION", required=True)
    score = sub.add_parser(
        "score", help="the leaderboard's numbers for a submission zip against a split with ground truth",
        formatter_class=HelpFormatter,
        description="Reads every pose_sXXXXX.txt of the zip (refusing a malformed line with its file and line "
                    "number), scores the leaderboard's frames (every 5th query line of each scene's poses.txt) "
                    "and prints the leaderboard's metrics: a table, or JSON with --json. A scored frame without "
                    "a line counts as a failure, and so does every scored frame of a scene without a pose file "
                    "(the leaderboard's pooling) unless --scenes-in-zip is given.")
    score.add_argument("submission", type=Path, help="the submission zip (pose_sXXXXX.txt per scene)")
    score.add_argument("--dataset", required=True, type=Path,
                       help="the Map-free extraction root (holding val/) or a split folder of scenes")
    score.add_argument("--split", default="val", choices=["train", "val"],
                       help="split of an extraction root to score against (test has no ground truth)")
    score.add_argument("--all-frames", action="store_true",
                       help="score every query frame, not the leaderboard's subset")
    score.add_argument("--scenes-in-zip", action="store_true",
                       help="score only the scenes the zip has a pose file for (e.g. a one-scene check); by "
                            "default the split's other scenes count as failures, as on the leaderboard")
    score.add_argument("--json", action="store_true", help="print the numbers and counts as JSON")
    score.set_defaults(func=_score)


def _score(args) -> int:
    # Imported when the command runs, not for --help.
    from marepo.mapfree_metrics import leaderboard_table
    from marepo.mapfree_score import score_submission
    # A malformed zip (SubmissionError) or dataset (DatasetError) is a ValueError naming file and line.
    with user_errors(ValueError):
        result = score_submission(args.submission, args.dataset, args.split, args.all_frames, args.scenes_in_zip)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(leaderboard_table(result["metrics"]), end="")
    missing = result["scenes_without_pose_file"]
    left_out = " (left out: --scenes-in-zip)" if result["scenes_in_zip_only"] else ""
    print(f"\n{result['dataset']}: {result['scenes']} scenes, {result['scored_frames']} scored frames "
          f"({result['subset']} query frames), {result['failures']} without an estimate; "
          f"{len(missing)} scene(s) without a pose file{': ' + ', '.join(missing[:5]) if missing else ''}"
          f"{left_out}; {result['lines_not_scored']} submitted line(s) not scored")
    return 0
