"""ROAM (Room-Object Aware Movement, the paper's method): a Room-Object Extractor, a DUET room
navigator trained on reach paths, and an LLM in-room explorer with FREE clearance and the
detector's threshold (``agent``); ablation configs in ``configs/``."""
