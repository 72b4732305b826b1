"""`mcgru server`: the shared MLflow tracking server (`make server`), authenticated beyond this machine.

The stores may come from the environment as MLflow's own command line reads them
(``$MLFLOW_BACKEND_STORE_URI``, ``$MLFLOW_ARTIFACTS_DESTINATION``; `make server` passes
SERVER_STORE and SERVER_ARTIFACTS so): a database password on the command line is on the process
list for every user to read.
"""

from __future__ import annotations

import os

from mcgru.platform import home
from mcgru.tracking import server as tracking_server


def register(subparsers) -> None:
    server = subparsers.add_parser(
        "server", description="Serve an MLflow store over HTTP (mlflow server). On an address other than "
                              "loopback it runs MLflow's basic-auth app, or refuses to start without "
                              "authentication unless --open is given.",
        epilog="MLflow options after `--` pass through, e.g. `-- --workers 1`, but for those that mcgru sets "
               "(--host, --port, --app-name, the stores) or that could listen elsewhere (--gunicorn-opts, "
               "--waitress-opts, uvicorn's --host, --port, --uds, --fd), and any holding a credential.")
    server.add_argument("--backend-store-uri", default=None,
                        help="default: $MLFLOW_BACKEND_STORE_URI (a database password is better there: the process "
                             "list shows the command line), else the home's store, sqlite:///<home>/mlruns/mlflow.db")
    server.add_argument("--artifacts-destination", default=None,
                        help="default: $MLFLOW_ARTIFACTS_DESTINATION, else <home>/mlruns/artifacts")
    server.add_argument("--host", default="127.0.0.1", help="0.0.0.0: every address of this machine")
    server.add_argument("--port", type=int, default=5000)
    server.add_argument("--password-file", default=None, metavar="FILE",
                        help=f"the admin's password, its first line (else ${tracking_server.ADMIN_PASSWORD_ENV}); "
                             f"the admin's name: ${tracking_server.ADMIN_USER_ENV}, default "
                             f"{tracking_server.DEFAULT_ADMIN}")
    server.add_argument("--open", dest="serve_open", action="store_true",
                        help="serve without authentication on any address (anyone reaching it may write and delete)")
    server.add_argument("mlflow_options", nargs="*", metavar="MLFLOW_OPTION")
    server.set_defaults(handler=_server)


def _server(args) -> int:
    command = tracking_server.server_command(
        args.backend_store_uri or os.environ.get("MLFLOW_BACKEND_STORE_URI") or home.local_store_uri(),
        args.artifacts_destination or os.environ.get("MLFLOW_ARTIFACTS_DESTINATION")
        or str(home.store_folder() / "artifacts"), args.host, args.port,
        args.mlflow_options, password_file=args.password_file, serve_open=args.serve_open)
    tracking_server.serve(command)
    return 0
