"""`make bench`: the benchmarks of issue 10 (replay against a bare read of the cache, replay
cost linear in episodes and flat in their order, --workers 2 against 1, the paper-scale suite
from warm caches, `harness --help`, LLM-cache export/import memory, network calls of a
--llm-cache replay), run several times each and written as a table (Markdown + JSON) with the
machine it ran on. Never part of `make test`; `python -m bench --help`."""
