"""MLflow, one room: the store and the runs of trainings (`store`), the text the UI shows about
them (`descriptions`), the UI itself (`ui`), the retries and the pending writes of a run whose
store is away (`outbox`), and the shared tracking server (`server`).

The store's and the UI's names are this package's: ``tracking.Store``, ``tracking.open_run``,
``tracking.ui_hint`` ...
"""

from mcgru.tracking.store import (
                                  CHECKPOINT_ARTIFACT,
                                  CONFIG_ARTIFACT,
                                  PREDICTIONS_ARTIFACT,
                                  SUBSETS_ARTIFACT,
                                  TAG_CHECKPOINT_DIR,
                                  TAG_OPEN_TOKEN,
                                  TAG_PENDING,
                                  Store,
                                  check_access,
                                  checkpoint_source,
                                  create_store,
                                  delete_artifacts,
                                  download,
                                  experiment_tags,
                                  git_commit,
                                  is_server,
                                  log_evaluation,
                                  log_evaluation_artifacts,
                                  log_metrics,
                                  log_yaml,
                                  open_run,
                                  refusal,
                                  run_config,
                                  run_name,
                                  save_predictions,
                                  server_access,
)
from mcgru.tracking.ui import UI_HOST, UI_PORT, serve_ui, ui_arguments, ui_command, ui_hint, ui_url

__all__ = ["CHECKPOINT_ARTIFACT", "CONFIG_ARTIFACT", "PREDICTIONS_ARTIFACT", "SUBSETS_ARTIFACT", "TAG_CHECKPOINT_DIR",
           "TAG_OPEN_TOKEN", "TAG_PENDING", "Store", "check_access", "checkpoint_source", "create_store",
           "delete_artifacts", "download", "experiment_tags", "git_commit", "is_server", "log_evaluation",
           "log_evaluation_artifacts", "log_metrics", "log_yaml", "open_run", "refusal", "run_config", "run_name",
           "save_predictions", "server_access", "UI_HOST", "UI_PORT", "serve_ui", "ui_arguments", "ui_command",
           "ui_hint", "ui_url"]
