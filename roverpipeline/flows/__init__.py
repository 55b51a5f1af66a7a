"""Prefect flows: the DAGs of the pipeline, wiring only.

A flow is a list of stages (``tasks._stage.Stage``, one per module in ``tasks/``), each
given its config and taking the artifacts the stages before it made, by name; the stage
contract (cache key = artifact key once committed, retries on I/O only) is in
``tasks/_stage.py``. Flow parameters and task results stay small JSON: artifact
references and store URIs, never arrays or tables. A flow run ends with one table
artifact of counts per outcome.

Training tasks (``training/tasks.py``: the detector, its scores, the distance networks)
are not cached: they write model files, scores and registry rows, not artifacts, and a
new run is a new model.

The flows: ``nightly`` (ingest, enhance, detect, match, triangulate), ``training_set``
(ingest, enhance, label), ``train_ann`` (the distance networks and their promotion gate)
and ``train_detector``.
"""
