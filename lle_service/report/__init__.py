"""``lle-service report``: the paper's figures and tables regenerated from MLflow, with
statistics that hold at small n.

    lle-service report --experiment NAME | --sweep-id ID [--tracking-uri URI] [--out DIR]
                       [--metric KEY] [--normalize reference|none] [--references PATH]
                       [--allow-mixed-provenance] [--no-checkpoints] [--no-log] ...
    lle-service references ENV... [--protocol P | --horizon N] [--episodes N] [--seed N]

Reads the training runs of an experiment (or of a sweep, by its ``sweep_id`` tag), checks
that they ran the same code (their provenance tags; a mix is refused unless allowed, then
flagged), writes a self-contained folder (``index.html`` embedding 150 dpi PNG figures that
link to their SVGs, CSV tables under ``tables/``) and logs it as the artifacts (``report/``) of
a new run tagged ``lle_service.report=1`` in the experiment ``<name>-reports`` (never among
the trials). The headline metric is the
deterministic policy's evaluation return; scores are normalised per env by fixed reference
scores (``references``: the random policy's measured return, the env's maximum), never by
the compared runs. Sections: provenance, runs, references, learning curves, ablations, final
scores per env, rliable aggregates across envs with performance profiles, IQM
sample-efficiency curves, probabilities of improvement, hyperparameter sensitivity (a sampled
sweep's: the best configuration per method, early-stopped trials, sensitivity and fANOVA
importance of each sampled hyperparameter), local
reconstruction error and attention maps from checkpoints, and a compute table. Only FINISHED
runs that logged the metric are averaged; every other run is listed with the reason it was
left out. Every cell with fewer than 5 runs is marked. The statistical definitions are in
:mod:`lle_service.report.stats`, the checkpoint analyses in
:mod:`lle_service.report.checkpoints`.

Modules: ``commands`` (CLI: report, attention, references), ``build`` (``build_report``),
``context`` (options and what sections share), ``selection`` (which runs are averaged),
``provenance_check`` (commits and versions of the runs), ``references`` (the reference table),
``sections`` and ``checkpoint_section`` (the page's sections), ``tuning`` (a sampled sweep's
configurations and its sections), ``importance`` (fANOVA), ``data`` (MLflow reads),
``stats`` (numbers), ``plots`` (figures), ``page`` (HTML and CSV), ``checkpoints`` and
``attention`` (analyses of a trained module). The report sits beside ``orchestration`` and
never imports it.
"""
