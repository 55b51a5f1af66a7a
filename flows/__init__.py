"""Prefect flows: the DAGs of the pipeline, wiring only.

Conventions every flow and task follows:

- A stage's code lives in ``tasks/<stage>.py``: a frozen config dataclass (its fields are
  part of the artifact key), a plain ``run(conf, inputs, store)`` that reads committed
  artifacts, calls the core (``rovervision``) chunk by chunk, writes one output artifact and
  returns its reference, returning at once when that artifact is already committed; and a
  thin ``@task`` around ``run``.
- Tasks take and return artifact references (``schemas.ArtifactRef``, as dicts) and store
  URIs, never arrays or tables: flow parameters and task results stay small JSON.
- A task's Prefect cache key is its output's artifact key (a hash of stage, stage version,
  config and input keys), and only once that artifact is committed; Prefect's default policy
  (which includes the run id) is never used. The store decides what is done, so a wiped
  PREFECT_HOME recomputes nothing and a wiped store recomputes everything.
- Retries only on I/O errors (``tasks.retry.failed_on_io``); bad data is quarantined with a
  reason and the run goes on.
- Work is chunked by pairs (tens per chunk) inside a stage's run; a flow run ends with one
  table artifact of counts per outcome.
- Training tasks (the detector, the distance network) and the detector's scoring are not
  cached: they write model files, scores and registry rows, not artifacts, and a new run is a
  new model.

The flows: ``nightly`` (ingest, enhance, detect, match, triangulate), ``training_set``
(label), ``train_ann`` (the distance networks and their promotion gate) and
``train_detector``.
"""
