"""vln-nf-harness: offline-replay evaluation of VLN-NF (false-premise VLN) with cached perception.

Stages (each its own module or package): ``world`` (loaders), ``reference`` (Alg. 1-3),
``env`` (graph environment), ``replay`` (agents -> run records), ``metrics`` / ``score``
(pure metrics and scoring), ``tables`` (the paper's tables), ``cli`` (the ``harness`` command).
"""

__version__ = "0.1.0"
