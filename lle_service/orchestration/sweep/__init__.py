"""``lle-service sweep``: a sweep file as one Ray Tune experiment.

Modules: ``specs`` (grid points -> trial specs and resources), ``trainable`` (one Tune
trial), ``search`` (a ``search`` block's Tune domains and search algorithm: Tune's seeded
random draws, or Optuna's TPE per grid group), ``schedulers`` (ASHA, the median rule),
``mlflow_status`` (driver-side MLflow bookkeeping), ``storage`` (the sweep record,
the stop request and where Tune keeps its state), ``stop`` (checkpoint the running trials on
a stop signal), ``progress`` (the trial table the console shows), ``driver``
(``run_sweep``); the command line is in ``orchestration.commands``.

One Tune trial per grid point (``tune.grid_search`` over the expanded, validated
experiments) and sampled configuration (a ``search`` block: ``num_samples`` of them, each at
every grid point), each trial one MLflow run in the MLflow experiment named after the sweep,
tagged ``sweep_id``, ``trial_id``, ``env``, ``method``, ``seed`` (and ``protocol``; a sampled
trial also ``sampled.<path>`` and ``search.*``).

Fault tolerance
    Each trial runs the training loop of ``lle_service.orchestration.training`` inside a function
    trainable and reports one Tune result per iteration; every
    ``checkpoint.every_iterations`` iterations and after the last one it also reports a
    checkpoint: RLlib's ``Algorithm.save_to_path`` (module, optimizers, counters, metrics;
    the replay buffer only with ``checkpoint.store_buffer``) plus the loop state and the
    trial's MLflow run id (``trial_state.json``) and the weights-only module file and
    metadata that analysis commands load (``lle_service.checkpoints``). ``FailureConfig(max_failures)`` restarts
    a failed trial from its last checkpoint; the restored trial re-opens the same MLflow run
    and does not log again the env steps that run already holds (MLflow cannot delete
    metric points), so each metric stays one strictly increasing series. A trial that
    fails for good is marked FAILED in MLflow by the driver (``_MlflowStatus``).

Resume
    The Tune experiment lives in ``STORAGE/<sweep id>`` (sweep id = ``<name>-<date>-<time>``).
    ``lle-service sweep FILE --resume`` restores the newest sweep of that name there with
    ``Tuner.restore`` (a new ``Tuner`` would start over): finished trials stay finished,
    unfinished and errored ones continue from their last checkpoint in their own MLflow
    runs. On SIGINT / SIGTERM the driver first has every running trial checkpoint its
    current state (``stop``), then ends the Tune run; the runs are marked KILLED and RUNNING
    again on resume. A driver killed outright leaves them RUNNING until a resume re-attaches
    them, or until ``train`` / ``sweep`` / ``status`` find their heartbeat stale and mark
    them FAILED (``lle_service.tracking.mark_stale_runs``).
"""
