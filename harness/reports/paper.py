"""The numbers the VLN-NF paper reports, for reading the harness's tables beside them
(``harness tables --paper``).

Transcribed by hand from the paper's main comparison (``table:baseline``, the paper's Table 2:
VLN-NF ``val_unseen`` on real Matterport3D scans with the methods' real models), in the main
table's columns. They are the paper's figures, never computed here: the rows that carry them
say so, and a run's row is not comparable to them unless it ran on the same data with the
same models.
"""

from __future__ import annotations

from collections.abc import Sequence

import polars as pl

#: Where the figures come from, as a row label says it.
SOURCE = "paper, Table 2"

#: agent -> the paper's rows for it: (method as the paper names it, Coverage %, Len (reach),
#: Len (explore), Reach SR %, Reach&Decision SR %, Reach SPL %, REV-SPL %).
MAIN: dict[str, tuple[tuple[str, float, float, float, float, float, float, float], ...]] = {
    "duet": (("DUET", 69.5, 13.1, 7.8, 53.8, 33.8, 37.0, 4.2),),
    "navgpt": (("NavGPT", 59.1, 10.6, 2.7, 8.2, 5.4, 7.0, 1.0),),
    "mapgpt": (("MapGPT", 63.3, 13.3, 3.5, 30.0, 14.0, 18.2, 3.2),),
    "som": (("SoM-Gemini-2.0-Flash", 80.9, 10.0, 14.2, 39.4, 22.0, 28.9, 1.5),),
    "roam": (("ROAM-GPT-3.5", 82.1, 11.2, 9.9, 58.6, 37.6, 44.1, 6.1),
             ("ROAM-GPT-4o", 82.8, 12.8, 22.0, 62.6, 41.4, 45.4, 5.6)),
}
#: The main table's columns the paper's rows fill, in ``MAIN``'s order.
COLUMNS = ("Coverage", "Len (reach)", "Len (explore)", "Reach SR", "Reach&Decision SR",
           "Reach SPL", "REV-SPL")

NOTE = (f"Rows marked ({SOURCE}) are the numbers the paper reports on real VLN-NF val_unseen "
        "with the methods' real models, transcribed from it; they are not computed here, and "
        "a run's row compares with them only where it ran on the same data and models.")


def with_paper_rows(frame: pl.DataFrame, agents: Sequence[str]) -> pl.DataFrame:
    """The main table with, after the last row of each agent the paper reports, that agent's
    paper rows. ``agents``: each row's agent. Cells the paper has no figure for (Episodes,
    Errors) are null, which the renderers print as n/a."""
    if frame.is_empty():
        return frame
    rows = frame.to_dicts()
    out: list[dict[str, object]] = []
    for k, (row, agent) in enumerate(zip(rows, agents, strict=True)):
        out.append(row)
        last = k + 1 == len(rows) or agents[k + 1] != agent
        if last:
            for method, *values in MAIN.get(agent, ()):
                paper: dict[str, object] = dict.fromkeys(row)
                paper.update({"Setting": row["Setting"], "Method": f"{method} ({SOURCE})"})
                paper.update(dict(zip(COLUMNS, values, strict=True)))
                out.append(paper)
    return pl.DataFrame(out, schema=frame.schema)
