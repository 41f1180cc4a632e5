"""The paper's experiment as one command (``fapl experiment paper``): train every method,
evaluate them all on the same unseen test cases, write the report (docs/experiment.md).

- :mod:`trainer.experiment.budgets`: the ``full`` (paper), ``small`` and ``tiny`` counts;
- :mod:`trainer.experiment.paper`: the runs, resumable, one directory each;
- :mod:`trainer.experiment.jobs`: the runs as the service's jobs, spread over its workers
  (``--url``);
- :mod:`trainer.experiment.report`: Table 1, Fig. 5, learning curves, results.json;
- :mod:`trainer.experiment.reference`: the paper's own numbers.
"""
