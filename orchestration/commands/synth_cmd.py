"""``marepo synth``: render the synthetic world into a Map-free or DSAC*-layout dataset.

Two forms: ``marepo synth CONFIG [--set synth.k=v]`` renders the preset's ``synth`` section into
``run.dataset`` in ``run.layout``; ``marepo synth --layout L --scenes N --frames N --out DIR [--seed S]
[--size WxH]`` renders without a preset. Both are idempotent: complete scenes are skipped.
"""

from __future__ import annotations

import argparse
import os

from marepo.config import ConfigError, from_dict
from orchestration.cli_args import HelpFormatter


def register(subparsers) -> None:
    parser = subparsers.add_parser("synth", help="render a synthetic dataset (Map-free or DSAC* layout)",
                                   formatter_class=HelpFormatter, description=__doc__)
    parser.add_argument("config", nargs="?", help="preset name or YAML file (renders its synth section)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set synth.scenes=3 (with CONFIG)")
    parser.add_argument("--layout", choices=["mapfree", "dsac"], help="dataset layout (without CONFIG)")
    parser.add_argument("--scenes", type=int, help="number of scenes (without CONFIG)")
    parser.add_argument("--frames", type=int, help="frames per scan (without CONFIG)")
    parser.add_argument("--out", help="dataset root folder (without CONFIG)")
    parser.add_argument("--seed", type=int, help="world seed (without CONFIG; default 0)")
    parser.add_argument("--size", help="frame size WxH, e.g. 540x720 (without CONFIG; dsac writes it landscape)")
    parser.add_argument("--workers", type=int, default=0, help="parallel processes (0 = all cores)")
    parser.set_defaults(func=_run)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size: expected WxH, e.g. 540x720, got {text!r}") from None
    return width, height


def resolve(args: argparse.Namespace):
    """``(SynthConfig, layout, out_dir)`` from either form of the command line."""
    # Imported when the command runs, not for --help: the renderer, and pipelines.config's stages (torch).
    from marepo.datasets.synth import SynthConfig
    flags = {"--layout": args.layout, "--scenes": args.scenes, "--frames": args.frames, "--out": args.out,
             "--seed": args.seed, "--size": args.size}
    if args.config:
        from pipelines.config import load_config
        given = [name for name, value in flags.items() if value is not None]
        if given:
            raise ConfigError(f"{', '.join(given)}: not used with a CONFIG; use --set synth.<key>=<value> "
                              f"or --set run.dataset=... / run.layout=...")
        cfg = load_config(args.config, args.overrides)
        if cfg.run.dataset.startswith("s3://"):
            raise ConfigError(f"run.dataset={cfg.run.dataset}: marepo synth writes a local folder; render to one "
                              "(--set run.dataset=DIR), then copy it with `marepo datasets upload DIR s3://...`")
        return cfg.synth, cfg.run.layout, cfg.run.dataset
    if args.overrides:
        raise ConfigError("--set needs a CONFIG; without one use --scenes/--frames/--size/--seed")
    missing = [name for name in ("--layout", "--scenes", "--frames", "--out") if flags[name] is None]
    if missing:
        raise ConfigError(f"missing {', '.join(missing)} (or give a CONFIG preset)")
    values = {"scenes": args.scenes, "frames_per_scan": args.frames}
    if args.seed is not None:
        values["seed"] = args.seed
    if args.size:
        values["width"], values["height"] = _parse_size(args.size)
    synth = from_dict(SynthConfig, values, "synth")
    return synth, args.layout, args.out


def _run(args) -> int:
    from marepo.datasets.synth import generate_dataset, scenes_to_render  # as in resolve
    synth, layout, out = resolve(args)
    workers = args.workers or os.cpu_count() or 1
    todo = scenes_to_render(synth, layout, out)
    generate_dataset(synth, layout, out, workers=min(workers, synth.scenes))
    done = (f"rendered {len(todo)}, {synth.scenes - len(todo)} already complete" if todo else
            "nothing rendered: every scene was already complete with these settings")
    print(f"{out}: {synth.scenes} {layout} scenes, {synth.frames_per_scan} frames per scan ({done})")
    return 0
