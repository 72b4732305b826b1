"""Fragility curves from a trained surrogate, checked against its simulator (issue 36; docs/fragility.md).

A multiple-stripe analysis (`study`): every record of a set scaled to each intensity stripe (PGA,
g) and predicted on each structure by the surrogate, in batches, and, with the check, analysed by
the case's simulator through `mcgru.simulate.runner`; per damage state (a peak drift the case
declares with its source) a lognormal fragility fitted by maximum likelihood over the stripes
(`fit`, Baker 2015), with a band from the calibrated intervals; `analysis.run` does it all in
order, `report` writes the tables and the figure and logs the MLflow run.
"""

from __future__ import annotations

from mcgru.fragility.fit import Curve
from mcgru.fragility.study import State, damage_states


def latest_run(case: str, tracking_uri: str | None = None, *, model: str = "mcgru", preset: str = "paper") -> str:
    """The id of the latest FINISHED training of ``model`` on ``case`` at ``preset`` in the store
    of ``tracking_uri`` (not a trial of a study: no parent run); ValueError naming the store otherwise."""
    from mcgru import tracking
    from mcgru.platform import masking
    from mcgru.tracking import descriptions

    store = tracking.Store.of(tracking_uri)
    if store.database is not None and not store.database.is_file():
        raise ValueError(f"no MLflow store at {masking.masked(store.tracking_uri)}: train a model first "
                         f"(make train CASE={case})")
    client = store.client()
    experiments = [e.experiment_id for e in client.search_experiments()]
    query = (f"tags.`case` = '{case}' and tags.`model` = '{model}' and tags.`preset` = '{preset}' and "
             f"tags.`{descriptions.RUN_TYPE_TAG}` = 'train' and attributes.status = 'FINISHED'")
    runs = client.search_runs(experiments, query, order_by=["attributes.start_time DESC"], max_results=50)
    for run in runs:
        if "mlflow.parentRunId" not in run.data.tags:
            return run.info.run_id
    raise ValueError(f"no FINISHED {preset}-preset {model} training of {case} in "
                     f"{masking.masked(store.tracking_uri)}: train one first (make train CASE={case})")


__all__ = ["Curve", "State", "damage_states", "latest_run"]
