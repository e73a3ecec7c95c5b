"""Scoring runs: the reference paths (the paper's Alg. 1-3), the metrics, ``harness score``,
and a run written out as REVERIE-format predictions."""
