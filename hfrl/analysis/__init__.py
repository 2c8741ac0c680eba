"""Analysis beyond the paper's tables (notebooks 02–04 and 06–08, ``python -m hfrl compare``), on the evaluation
protocol and the run store of :mod:`hfrl.experiments`:

* :mod:`~hfrl.analysis.stats` — means and confidence intervals over seeds, the paper-style summary tables, paired
  gaps to LQR on the same test episodes, the verdict text.
* :mod:`~hfrl.analysis.wide` — the wide test (many more initial states per μ), seed ensembles, their pairing.
* :mod:`~hfrl.analysis.diagnostics` — phases, hand-over, fixed points and action values of one policy.
* :mod:`~hfrl.analysis.run_diagnostics` — the same for completed runs, as tables.
* :mod:`~hfrl.analysis.planner` — the planner's headroom above LQR.
* :mod:`~hfrl.analysis.rollouts` — cached heatmap rollouts of runs and baselines.
* :mod:`~hfrl.analysis.compare` — finished runs grouped by variant and compared with LQR.

Imports the layers below it, never the other way round; only :mod:`hfrl.plots` sits above it.
"""
