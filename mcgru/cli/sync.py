"""`mcgru sync`: log what a training could not log to its store (`mcgru.tracking.outbox`)."""

from __future__ import annotations


def register(subparsers) -> None:
    sync = subparsers.add_parser(
        "sync", description="Log to its MLflow store what run RUN_ID could not log when its training ended "
                            "(a tracking server away past tracking.server_wait_s, a full disk): the metrics, "
                            "test artifacts, checkpoint, model and status that the training named, from the "
                            "run's checkpoint folder (its outbox.json and checkpoints).")
    sync.add_argument("run_id", metavar="RUN_ID")
    sync.add_argument("--checkpoint-dir", metavar="DIR",
                      help="the folder of the training's checkpoint folders (tracking.checkpoint_dir; default: "
                           "the store's, <home>/mlruns/checkpoints for a server)")
    sync.add_argument("--tracking-uri", help="the store, if it moved (default: the one the training used)")
    sync.add_argument("--wait", type=float, metavar="SECONDS",
                      help="how long to retry a server that does not answer (default: the run's "
                           "tracking.server_wait_s)")
    sync.set_defaults(handler=_sync)


def _sync(args) -> int:
    from mcgru.training import sync

    if args.wait is not None and args.wait < 0:
        raise ValueError(f"--wait {args.wait:g}: must be >= 0 seconds")
    if not sync(args.run_id, args.checkpoint_dir, tracking_uri=args.tracking_uri, wait_s=args.wait):
        return 1
    print(f"run {args.run_id}: everything is logged")
    return 0
