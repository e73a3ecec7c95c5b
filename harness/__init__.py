"""vln-nf-harness: offline-replay evaluation of VLN-NF (false-premise VLN) with cached perception.

Floors, each importing only those below it (``docs/layout.md``; ``tests/project/test_layering.py``
enforces the order), from the ground up: ``core``, ``world``, ``engine``, the perception and
LLM caches (the top-level ``cache`` package), ``runtime`` (agent API, environment, replay),
``scoring`` (references, metrics, score), ``reports`` and ``dataset``, ``suite``, and ``cli``
(the ``harness`` command, the only floor that imports click).
"""

__version__ = "0.1.0"
