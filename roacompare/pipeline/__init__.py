"""The experiment pipeline: specs and profiles, experiment kinds, the runner, executors,
provenance, the report and the figures, the paper's knowledge, the command line.

It imports the library (``roacompare``'s flat modules) and is never imported by it; the
user API reaches it only through :func:`roacompare.run_experiment` and
:func:`roacompare.load_results` (:mod:`roacompare.pipeline.api`). Modules, from the top:
``cli`` (``python -m roacompare.tables``), ``api``, ``report`` and ``plots``, ``claims``,
``runner``, ``calibration``, ``outputs``, ``executors``, ``progress``, ``runsfile``,
``provenance``, ``cells``, ``specs``, ``kinds``, ``pivots``, ``paper``, ``schema``,
``errors``.
"""
