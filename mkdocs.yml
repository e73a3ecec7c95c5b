# The guide as a site: `pip install -e '.[docs]'`, then `mkdocs serve` or `mkdocs build`.
# tests/test_docs.py builds it with --strict, so a broken link or a page left out fails.
site_name: vln-nf-harness
docs_dir: docs
site_dir: build/site
nav:
  - Home: index.md
  - Guide:
      - Worlds: worlds.md
      - Running: running.md
      - Perception: perception.md
      - LLMs: llms.md
      - Agents: agents.md
      - Tables: tables.md
      - Tables on real REVERIE: tables-real.md
      - Scaling out: scaling.md
      - Extending: extending.md
  - Reference:
      - What an agent can see: integrity.md
      - Running an agent isolated: isolation.md
      - The agent protocol: agent-protocol.md
      - SQL over runs: sql.md
      - The layout: layout.md
      - Measurements: measurements.md
      - Benchmarks: benchmarks.md
validation:
  omitted_files: warn
  # Links from the repository root (/bench/results/...) name files outside the guide; they
  # work on a forge, not in the site, and tests/test_docs.py checks that each one exists.
  absolute_links: info
  unrecognized_links: warn
  anchors: warn
