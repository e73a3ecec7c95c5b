"""Where the tests' files lie, whatever folder of ``tests/`` a test module sits in."""

from pathlib import Path

#: ``tests/``: the shared helpers (``*_kit.py``, the probe agents) and ``conftest.py``.
TESTS = Path(__file__).resolve().parent
#: The checkout.
REPO = TESTS.parent
#: ``../shared`` beside the checkout (the paper, the real data).
SHARED = REPO.parent / "shared"
