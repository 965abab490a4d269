"""``marepo ui [STORAGE]``: the MLflow UI of a local storage root's store (``<STORAGE>/mlflow.db``), its
artifacts served from the ``mlartifacts`` folder beside it, opened on an experiment's runs table."""

from __future__ import annotations

from orchestration.cli_args import HelpFormatter, UserError


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "ui", help="MLflow UI of a storage root's runs (the local SQLite store), in the foreground",
        formatter_class=HelpFormatter,
        description="Serves STORAGE/mlflow.db with its artifacts from STORAGE/mlartifacts on 127.0.0.1 and "
                    "prints the address of the experiment's runs table (the model-training view, every stage "
                    "run a row). A copied or moved storage root opens with its own artifacts. A run with "
                    "--mlflow-uri (a server) prints its runs page instead.")
    parser.add_argument("storage", nargs="?", default="runs",
                        help="the storage root (run.storage) or any folder holding mlflow.db")
    parser.add_argument("--experiment", default="", help="experiment name (default: the one last written to)")
    parser.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (0 = any free port)")
    parser.set_defaults(func=_ui)


def _experiment_id(tracking_uri: str, name: str) -> str:
    """The id of experiment ``name``, or of the experiment whose runs were written last."""
    from orchestration.tracking import client
    mlc = client(tracking_uri)
    if name:
        exp = mlc.get_experiment_by_name(name)
        if exp is None:
            raise UserError(f"--experiment {name}: no such experiment in {tracking_uri}")
        return exp.experiment_id
    experiments = [e for e in mlc.search_experiments() if e.name != "Default"] or mlc.search_experiments()
    return max(experiments, key=lambda e: e.last_update_time or 0).experiment_id


def _ui(args) -> int:
    from orchestration.commands.serve_cmd import wait_for_interrupt
    from orchestration.runtime import local_artifact_root
    from orchestration.services import MlflowServer
    from orchestration.tracking import runs_page_url
    from pipelines.store.storage import LocalStorage, Storage
    storage = Storage.from_uri(args.storage)
    if not isinstance(storage, LocalStorage):
        raise UserError(f"{args.storage}: not a local folder; a run on object storage keeps its MLflow store "
                        "in ./mlflow (marepo ui mlflow), or use `marepo serve mlflow` and --mlflow-uri")
    store = storage.root / "mlflow.db"
    if not store.is_file():
        raise UserError(f"{store}: no MLflow store here (a run creates it in its storage root)")
    tracking_uri = f"sqlite:///{store.resolve()}"
    experiment = _experiment_id(tracking_uri, args.experiment)
    with MlflowServer(tracking_uri, str(local_artifact_root(tracking_uri)), port=args.port or None) as server:
        url = runs_page_url(server.tracking_uri, experiment)
        print(f"MLflow UI of {store.resolve().parent}: open\n\n  {url}\n")
        print("Ctrl-C stops the server.", flush=True)
        code = wait_for_interrupt(server)
    print("stopped.")
    return code
