"""Imported ahead by the helpers that the engine tests start with ``start_helpers``: it leaves
``preloaded-<pid>`` in the folder ``$ENGINE_TEST_MARKER``, so a test can tell which processes
were started ahead."""

from __future__ import annotations

import os
from pathlib import Path

Path(os.environ["ENGINE_TEST_MARKER"], f"preloaded-{os.getpid()}").write_text("")
