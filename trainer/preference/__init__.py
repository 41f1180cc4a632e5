"""Learning the reward from preferences (issue 10's core): segments to label, the
ground-truth social score and synthetic raters, the judgement-source interface and the
aggregation of judgements, Bradley-Terry fitting of the reward ensemble, query selection,
and the quality measures. See docs/preference.md.

Modules: :mod:`~trainer.preference.segments`, :mod:`~trainer.preference.score`,
:mod:`~trainer.preference.raters`, :mod:`~trainer.preference.source` (the Protocol),
:mod:`~trainer.preference.synthetic`, :mod:`~trainer.preference.aggregate`,
:mod:`~trainer.preference.learn`, :mod:`~trainer.preference.selection`,
:mod:`~trainer.preference.metrics`, :mod:`~trainer.preference.curve`.
"""
