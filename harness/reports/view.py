"""``harness view``: one episode of a run as a self-contained HTML page.

The page has no external resource (inline SVG, CSS and a few lines of JS; it works offline
from a file:// URL) and shows:

* the floor plan of the episode's scan: every viewpoint at its (x, y) position and every
  navigation edge, one panel per level; the target room's viewpoints filled, the viewpoints that
  see the REVERIE target ringed, the start marked;
* the reference path (reach, then exploration; ``harness.references.paths``) and the agent's path,
  numbered by step; a move between levels is drawn as a dashed stub in both panels;
* per step: where the agent stood, the step's event kind, the observation text, each model
  call's answer (its input folded), the parsed action, the events and the executed action.
  Clicking a step highlights its viewpoint on the plan.

The run's data come from the run folder (``harness.reports.show.load_episode``, the loading ``harness
show`` uses) and the scan and reference from the world the manifest names (or ``root``).

Levels: MP3D records no level per viewpoint, so viewpoints are grouped by floor height
(camera z minus camera height): sorted heights split where two differ by 1 m or more, and a
group of fewer than 3 viewpoints (a stair landing) joins the nearest group below (above if
none is below).
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from pathlib import Path

from harness.core.errors import HarnessError
from harness.core.tempfiles import write_atomic
from harness.reports.show import load_episode
from harness.runtime.records import EpisodeRecord, RunManifest
from harness.runtime.trace import StepRecord
from harness.world.types import Episode, Scan

LEVEL_GAP_M = 1.0
MIN_LEVEL_SIZE = 3
PANEL_W = 460  # px of the plan's longer side
MARGIN = 24


def levels(scan: Scan, viewpoints: Sequence[str] | None = None) -> list[list[str]]:
    """The scan's viewpoints grouped into levels, lowest first (module docstring)."""
    vps = sorted(viewpoints if viewpoints is not None else scan.graph.nodes)
    floor = {v: scan.viewpoints[v].position[2] - scan.viewpoints[v].height for v in vps}
    order = sorted(vps, key=lambda v: (floor[v], v))
    groups: list[list[str]] = []
    for v in order:
        if groups and floor[v] - floor[groups[-1][-1]] < LEVEL_GAP_M:
            groups[-1].append(v)
        else:
            groups.append([v])
    big = [i for i, g in enumerate(groups) if len(g) >= MIN_LEVEL_SIZE]
    if not big:
        return [sorted(vps)] if vps else []
    merged: dict[int, list[str]] = {i: list(groups[i]) for i in big}
    for i, g in enumerate(groups):
        if i in merged:
            continue
        below = [b for b in big if b < i]
        merged[below[-1] if below else big[0]].extend(g)
    return [sorted(merged[i]) for i in big]


def _esc(text: object) -> str:
    return html.escape(str(text), quote=True)


class _Plan:
    """Pixel coordinates of one level's viewpoints (x right, y up in the world -> up on the
    page)."""

    def __init__(self, scan: Scan, vps: Sequence[str]) -> None:
        xs = [scan.viewpoints[v].position[0] for v in vps]
        ys = [scan.viewpoints[v].position[1] for v in vps]
        self.x0, self.y1 = min(xs), max(ys)
        span = max(max(xs) - self.x0, self.y1 - min(ys), 1.0)
        self.scale = (PANEL_W - 2 * MARGIN) / span
        self.width = round((max(xs) - self.x0) * self.scale) + 2 * MARGIN
        self.height = round((self.y1 - min(ys)) * self.scale) + 2 * MARGIN
        self.scan = scan

    def xy(self, v: str) -> tuple[float, float]:
        x, y, _ = self.scan.viewpoints[v].position
        return (round(MARGIN + (x - self.x0) * self.scale, 1),
                round(MARGIN + (self.y1 - y) * self.scale, 1))


def _polyline(plan: _Plan, path: Sequence[str], on_level: set[str], cls: str) -> list[str]:
    """Segments of ``path`` on this level (solid) and stubs of moves to another (dashed)."""
    out = []
    for a, b in zip(path, path[1:], strict=False):
        if a not in on_level and b not in on_level:
            continue
        (x1, y1), (x2, y2) = plan.xy(a), plan.xy(b)
        if a in on_level and b in on_level:
            out.append(f'<line class="{cls}" x1="{x1}" y1="{y1}" x2="{x2}" y2="{y2}"/>')
        else:  # a stair move: half the way, dashed
            if a not in on_level:
                (x1, y1), (x2, y2) = (x2, y2), (x1, y1)
            mx, my = round((x1 + x2) / 2, 1), round((y1 + y2) / 2, 1)
            out.append(f'<line class="{cls} stair" x1="{x1}" y1="{y1}" x2="{mx}" y2="{my}"/>')
    return out


def level_svg(scan: Scan, vps: Sequence[str], room: frozenset[str], sees_target: frozenset[str],
              start: str, agent_path: Sequence[str], ref_path: Sequence[str], title: str) -> str:
    """One level's floor plan as an inline SVG."""
    plan = _Plan(scan, vps)
    on = set(vps)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" class="plan" width="{plan.width}" '
             f'height="{plan.height}" viewBox="0 0 {plan.width} {plan.height}" role="img" '
             f'aria-label="{_esc(title)}"><title>{_esc(title)}</title>']
    for a, b in sorted(tuple(sorted(e)) for e in scan.graph.edges):
        if a in on and b in on:
            (x1, y1), (x2, y2) = plan.xy(a), plan.xy(b)
            parts.append(f'<line class="edge" x1="{x1}" y1="{y1}" x2="{x2}" y2="{y2}"/>')
    parts += _polyline(plan, ref_path, on, "ref")
    parts += _polyline(plan, agent_path, on, "agent")
    for v in sorted(on):
        x, y = plan.xy(v)
        cls = ["vp"] + (["room"] if v in room else []) + (["sees"] if v in sees_target else [])
        cls += ["start"] if v == start else []
        parts.append(f'<circle id="vp-{_esc(v)}" class="{" ".join(cls)}" cx="{x}" cy="{y}" '
                     f'r="{7 if v == start else 5}"><title>{_esc(v)}'
                     f'{" (target room)" if v in room else ""}</title></circle>')
    # Step numbers of the agent's path: where each step stood (label once per viewpoint,
    # listing every step there).
    at: dict[str, list[int]] = {}
    for k, v in enumerate(agent_path):
        at.setdefault(v, []).append(k)
    for v, ks in sorted(at.items()):
        if v in on:
            x, y = plan.xy(v)
            label = ",".join(str(k) for k in ks[:6]) + ("..." if len(ks) > 6 else "")
            parts.append(f'<text class="stepno" x="{x + 7}" y="{y - 7}">{label}</text>')
    parts.append("</svg>")
    return "".join(parts)


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:1.5em;color:#222;max-width:1400px}
h1{font-size:1.3em} h2{font-size:1.1em;margin-top:1.5em}
.meta td{padding:1px 10px 1px 0;vertical-align:top} .meta td:first-child{color:#666}
.layout{display:grid;grid-template-columns:auto minmax(0,1fr);gap:20px;align-items:start}
.plans{position:sticky;top:0;max-height:100vh;overflow:auto;display:flex;flex-direction:column;
gap:12px} figure{margin:0} figcaption{color:#555}
svg.plan{background:#fafafa;border:1px solid #ddd}
.edge{stroke:#c8c8c8;stroke-width:1.5}
.ref{stroke:#2a9d3a;stroke-width:6;stroke-opacity:.35;stroke-linecap:round}
.agent{stroke:#1f5fbf;stroke-width:2.5;stroke-linecap:round}
.stair{stroke-dasharray:5 4}
.vp{fill:#fff;stroke:#888;stroke-width:1.2} .vp.room{fill:#ffd27a;stroke:#c98a00}
.vp.sees{stroke:#d62828;stroke-width:3} .vp.start{fill:#1f5fbf}
.vp.hl{fill:#e63946;r:9}
.stepno{font-size:10px;fill:#1f5fbf}
.legend span{margin-right:14px} .sw{display:inline-block;width:14px;height:10px;margin-right:4px}
.step{border:1px solid #ddd;border-radius:4px;margin:8px 0;padding:6px 10px;cursor:pointer}
.step.sel{border-color:#e63946;box-shadow:0 0 0 2px #e6394633}
.kind{font-size:12px;padding:1px 6px;border-radius:3px;background:#e8f4e8}
.kind.bad{background:#fde2e2}
pre{white-space:pre-wrap;background:#f5f5f5;padding:6px;margin:4px 0;max-height:24em;overflow:auto}
details summary{color:#555}
"""

_JS = """
document.querySelectorAll('.step').forEach(function(s){
  s.addEventListener('click',function(){
    document.querySelectorAll('.step.sel').forEach(function(e){e.classList.remove('sel')});
    document.querySelectorAll('.vp.hl').forEach(function(e){e.classList.remove('hl')});
    s.classList.add('sel');
    var c=document.getElementById('vp-'+s.dataset.vp); if(c){c.classList.add('hl')}
  });
});
"""


def _step_html(step: StepRecord, instr_id: str, cache: dict[tuple[str, int, int], str]) -> str:
    bad = step.kind != "ok"
    out = [f'<section class="step" id="step-{step.index}" data-vp="{_esc(step.viewpoint)}">',
           f'<b>step {step.index}</b> at <code>{_esc(step.viewpoint)}</code> '
           f'<span class="kind{" bad" if bad else ""}">{_esc(step.kind)}</span>']
    if step.observation:
        out.append(f'<div>observation</div><pre class="obs">{_esc(step.observation)}</pre>')
    for k, c in enumerate(step.calls):
        status = cache.get((instr_id, step.index, k), "?")
        out.append(f'<div>call {k}: {_esc(c.role)} {_esc(c.backend)}/{_esc(c.model)}, cache '
                   f'{_esc(status)}, tokens {c.prompt_tokens}+{c.completion_tokens}</div>')
        out.append(f"<details><summary>model input ({len(c.input)} characters)</summary>"
                   f"<pre>{_esc(c.input)}</pre></details>")
        if c.choices:
            out.append(f"<div>choices: {_esc(' | '.join(c.choices))}</div>")
        answer = c.output if not c.error else f"(failed: {c.error})"
        out.append(f'<div>answer</div><pre class="answer">{_esc(answer)}</pre>')
    for e in step.events:
        out.append(f'<div class="event">event {_esc(e.kind)}'
                   + (f": {_esc(e.detail)}" if e.detail else "") + "</div>")
    if step.parsed:
        out.append(f'<div class="parsed">parsed: <code>{_esc(step.parsed)}</code></div>')
    out.append(f'<div class="action">action: <code>{_esc(step.action)}</code></div></section>')
    return "\n".join(out)


def render(manifest: RunManifest, record: EpisodeRecord, cache: dict[tuple[str, int, int], str],
           episode: Episode, scan: Scan, steps: Sequence[StepRecord]) -> str:
    """The page of one episode (module docstring)."""
    from harness.references.episodes import episode_reference
    from harness.scoring.metrics import score_episode
    from harness.world.types import Decision

    try:
        room = scan.room(episode.goal)
    except KeyError as e:
        raise HarnessError(f"episode {episode.instr_id}: {e.args[0]}") from None
    sees = scan.viewpoints_seeing(episode.obj_id)
    try:
        ref = episode_reference(scan, episode)
    except (ValueError, KeyError) as e:  # no reference: the episode is not evaluable
        ref = None
        ref_path, scores = [], f"not scored: no reference ({e})"
    if ref is not None:
        ref_path = list(ref.reach_path) + list(ref.explore_path[1:])
        decision = Decision(record.decision) if record.decision else None
        s = score_episode(episode, record.trajectory, decision, record.pred_obj_id, scan, ref)
        # coverage and the exploration length are the room's: undefined where the agent never
        # entered it (the means of `harness score` leave such an episode out)
        away = "n/a (the target room was not reached)"
        coverage = f"{100 * s.coverage:.1f}%" if s.reached else away
        explore = f"{s.len_explore:.1f} m" if s.reached else away
        scores = (f"Reach {'yes' if s.reached else 'no'}, decision "
                  f"{'right' if s.decision_correct else 'wrong'}, coverage {coverage} "
                  f"(reference {100 * ref.coverage:.1f}%), Len reach {s.len_reach:.1f} m, "
                  f"explore {explore} (reference {ref.reach_length:.1f} / "
                  f"{ref.explore_length:.1f} m), REV-SPL {100 * s.rev_spl:.1f}%")
    lv = levels(scan)
    title = f"{manifest.run_id} / {record.instr_id}"
    meta = [("run", manifest.run_id), ("agent", manifest.agent),
            ("models", json.dumps({k: v for k, v in manifest.models.items()
                                   if k != "artifacts"}, sort_keys=True)),
            ("episode", record.instr_id), ("scan", scan.id),
            ("instruction", episode.instruction), ("target", episode.target or "-"),
            ("label", str(episode.label)), ("protocol", str(episode.protocol)),
            ("target room", f"{room.id} ({room.region_name})"),
            ("outcome", record.outcome), ("decision", record.decision or "-"),
            ("grounded", record.pred_obj_id or "-"), ("moves", record.steps),
            ("scores", scores)]
    if record.error:
        meta.append(("error", record.error))
    body = [f"<h1>{_esc(title)}</h1>", '<table class="meta">']
    body += [f"<tr><td>{_esc(k)}</td><td>{_esc(v)}</td></tr>" for k, v in meta]
    body.append("</table>")
    body.append('<div class="legend"><span><i class="sw" style="background:#1f5fbf"></i>agent '
                'path (step numbers)</span><span><i class="sw" style="background:#2a9d3a80">'
                '</i>reference path</span><span><i class="sw" style="background:#ffd27a"></i>'
                'target room</span><span><i class="sw" style="border:2px solid #d62828"></i>'
                'sees the REVERIE target</span><span>dashed: a move to another level</span>'
                '</div>')
    body.append('<div class="layout"><div class="plans" id="plans"><h2>Floor plan</h2>')
    for i, vps in enumerate(lv):
        cap = (f"level {i}" + (f" of {len(lv)}" if len(lv) > 1 else "")
               + f" ({len(vps)} viewpoints)")
        svg = level_svg(scan, vps, room.viewpoints, sees, episode.start, record.trajectory,
                        ref_path, cap)
        body.append(f"<figure>{svg}<figcaption>{_esc(cap)}</figcaption></figure>")
    body.append("</div>")
    body.append(f'<div id="steps"><h2>Steps ({len(steps)})</h2>')
    body += [_step_html(st, record.instr_id, cache) for st in steps]
    if not steps:
        body.append("<p>(this agent records no steps)</p>")
    body.append("</div></div>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_esc(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + f"\n<script>{_JS}</script>\n</body></html>\n")


def view_episode(run_dir: Path, instr_id: str, out: Path, root: str | Path | None = None
                 ) -> Path:
    """Write the page of one episode of a run to ``out`` (atomically); returns ``out``.

    ``root``: the world folder to read the scan from instead of the one the manifest names.
    """
    from harness.scoring.export import run_world

    loaded = load_episode(Path(run_dir), instr_id)
    m, r, cache = loaded.manifest, loaded.record, loaded.cache
    w = run_world(Path(run_dir), m, root)
    eps = {e.instr_id: e for e in w.episodes(m.config["split"])}
    if instr_id not in eps:
        raise HarnessError(f"{w.root}: split {m.config['split']} has no episode {instr_id!r} "
                           f"(run {m.run_id} holds it: another world?)")
    ep = eps[instr_id]
    page = render(m, r, cache, ep, w.scan(ep.scan), loaded.steps)
    out = Path(out)
    write_atomic(out, page.encode("utf-8"))
    return out
