"""recal.evaluations: the paper's evaluation on this simulator, and the ``recal`` command.

Procedural scenes (:mod:`.locomotion_scenes`, :mod:`.reach_scenes`), upstream commands
(:mod:`.commands`), the five tasks and their episodes (:mod:`.tasks`), metrics (:mod:`.metrics`),
the runner (:mod:`.runner`), the results table (:mod:`.table`) and figures (:mod:`.figures`),
data collection and distillation entry points (:mod:`.collect`, :mod:`.distill`), benchmarks
(:mod:`.bench`) and the CLI (:mod:`.cli`). Nothing imports this package.
"""
