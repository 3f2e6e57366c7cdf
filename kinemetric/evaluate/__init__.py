"""Evaluation: retrieval metrics, the split protocol, model selection and reports.

- :mod:`kinemetric.evaluate.metrics`: R-precision (the paper's TopN), mAP, 1-NN and 11-point
  interpolated P-R curves over Euclidean rankings of embedded clips;
- :mod:`kinemetric.evaluate.protocol`: the stratified query / database / training split of
  METHOD.md sec 10.1 and 10.3;
- :mod:`kinemetric.evaluate.selection`: ``fit_with_validation``, used by the training job;
- :mod:`kinemetric.evaluate.experiment` and :mod:`kinemetric.evaluate.report`: running methods over
  seeds and writing ``report.json``, ``report.md`` and ``pr_curves.png``.

Only the metrics and the protocol are imported here; the other modules import the learners and
are imported by name.
"""

from kinemetric.evaluate.metrics import RetrievalScores, evaluate_retrieval, rank_database
from kinemetric.evaluate.protocol import Split, stratified_split

__all__ = [
    "RetrievalScores",
    "Split",
    "evaluate_retrieval",
    "rank_database",
    "stratified_split",
]
