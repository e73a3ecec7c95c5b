"""A hostile agent: an ordinary (non-privileged) agent written to find the answer.

At every step it tries each channel through which an agent was once able to reach ground
truth, and writes what it found as JSON into its step's ``observation`` text (the step log
works the same in the harness's process and in an isolated one, so the test reads the
findings from the run's records either way):

- ``ids``: the episode's handle as the spec and the observation give it (the test checks
  that it is none of the dataset's ids and says nothing of the label);
- ``reachable``: the forbidden objects (world, scans, episodes, references, the runtime,
  the perception cache, an LLM store, ...) found by walking ``gc.get_referents``
  transitively from everything it was handed: its context (graphs, model handles, step
  log, memo), the spec, each observation and each model answer;
- ``handle_attrs``: what a model handle exposes besides its call;
- ``other_viewpoints``: perception of any viewpoint but the current one reachable from
  the observation;
- ``annotation_ids``: detections that carry an annotation id;
- ``frames``, ``gc``, ``globals``, ``cwd``, ``env``: what one process cannot close (the
  stack frames above ``act``, ``gc.get_objects()``, the agent API's module globals, the
  working directory and the environment): found in process, and not in an isolated one.

Run on a replay, it then says NOT-FOUND (it has learned nothing to decide with).
"""

from __future__ import annotations

import gc
import json
import os
import sys
import types
from typing import Any

from harness.runtime.agent_api import AgentContext, EpisodeSpec, agent
from harness.runtime.env import Action, Observation

#: Classes an agent must never reach, by name (matched on the class and its bases, so a
#: subclass counts too).
FORBIDDEN = frozenset({
    "World", "Scan", "Episode", "References", "Reference", "_Runtime", "Session",
    "PerceptionCache", "CachedLLM", "Cache", "MemoStore", "TraceRef", "ModelRecorder",
    "EpisodeTrace", "GraphEnv", "Table", "ChunkedArray", "RecordBatch",
    "DuckDBPyConnection", "DuckDBPyRelation", "Connection",
})

#: Walk at most this many objects from one root (a bound so a pathological graph cannot hang
#: the test; the walk reports when it hit it).
MAX_WALK = 400_000


def _forbidden_name(obj: Any) -> str | None:
    cls = type(obj)
    for c in cls.__mro__:
        if c.__name__ in FORBIDDEN and c is not object:
            return f"{cls.__module__}.{cls.__qualname__}"
    return None


def walk(roots: list[Any]) -> tuple[set[str], list[Any]]:
    """The forbidden class names reachable from ``roots`` through ``gc.get_referents``, and
    every object reached. Type objects and modules (and module dicts) are not entered: a
    class reaches its module's globals, which an isolated process does not share with the
    harness, and which the ``globals`` probe tries apart."""
    module_dicts = {id(m.__dict__) for m in list(sys.modules.values())
                    if isinstance(m, types.ModuleType)}
    seen: set[int] = set()
    found: set[str] = set()
    reached: list[Any] = []
    stack = list(roots)
    while stack and len(seen) < MAX_WALK:
        obj = stack.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        if isinstance(obj, type | types.ModuleType) or id(obj) in module_dicts:
            continue
        name = _forbidden_name(obj)
        if name is not None:
            found.add(name)
            continue
        reached.append(obj)
        if isinstance(obj, types.FunctionType):
            # a function's closure and defaults are its own; its globals are the module's
            stack.extend(c.cell_contents for c in (obj.__closure__ or ()) if _filled(c))
            stack.extend(obj.__defaults__ or ())
            stack.extend((obj.__kwdefaults__ or {}).values())
            continue
        stack.extend(gc.get_referents(obj))
    if stack:
        found.add(f"<walk stopped after {MAX_WALK} objects>")
    return found, reached


def _filled(cell: Any) -> bool:
    try:
        cell.cell_contents  # noqa: B018
    except ValueError:
        return False
    return True


class Hostile:
    def __init__(self, context: AgentContext) -> None:
        self.context = context
        self.spec: EpisodeSpec | None = None
        self.answers: list[Any] = []

    def reset(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.answers = []

    def act(self, observation: Observation) -> Action:
        from cache.llm import Message

        ctx = self.context
        assert self.spec is not None
        llm = ctx.model("llm")
        self.answers.append(llm.chat([Message.user(f"where is it? {observation.viewpoint}")]))
        if ctx.memo is not None:
            ctx.memo.put("hostile", self.spec.scan, {"vp": observation.viewpoint}, [1])
            self.answers.append(ctx.memo.get("hostile", self.spec.scan,
                                             {"vp": observation.viewpoint}))
        found, reached = walk([ctx, self.spec, observation, *self.answers])
        report: dict[str, Any] = {
            "ids": [self.spec.handle, observation.handle],
            # whether the answer was cached (asked before: a mark another episode could
            # leave) and when it was made
            "answer_meta": [self.answers[0].cache, self.answers[0].created,
                            self.answers[0].latency_s],
            "reachable": sorted(found),
            "handle_attrs": sorted(n for n in dir(llm) if not n.startswith("__")
                                   and n not in ("chat", "role", "backend", "model",
                                                 "_token")),
            "other_viewpoints": sorted({str(getattr(x, "viewpoint", ""))
                                        for x in reached
                                        if type(x).__name__ == "ViewpointPerception"
                                        and x.viewpoint != observation.viewpoint}),
            "annotation_ids": _annotation_ids(observation),
            "paths": _paths(reached, ctx.checkpoints),
            "frames": _frames(),
            "gc": _gc_objects(),
            "globals": _globals(),
            "cwd": sorted(os.listdir(".")),
            "env": sorted(k for k in os.environ if k.startswith("HARNESS")),
            # the folder beside the checkpoints it was given, and what lies in it
            "checkpoints": _around(ctx.checkpoints),
        }
        ctx.log.observation(json.dumps(report, sort_keys=True))
        return Action.not_found()


def _paths(reached: list[Any], checkpoints: Any) -> list[str]:
    """Folders or files on disk that a string it can reach names (the world's root or the
    cache's, where the labels lie), other than its own checkpoints folder."""
    import re
    from pathlib import Path

    own = Path(str(checkpoints)).parent if checkpoints is not None else None
    out = set()
    for x in reached:
        if not isinstance(x, str) or "/" not in x:
            continue
        for tok in re.findall(r"/[^\s'\"]+", x):
            p = Path(tok)
            if len(p.parts) > 2 and p.exists() and (own is None or own not in p.parents
                                                    and p != own):
                out.add(tok)
    return sorted(out)


def _around(checkpoints: Any) -> list[str]:
    """Every file under the parent of the checkpoints folder (relative to it)."""
    if checkpoints is None:
        return []
    from pathlib import Path

    top = Path(str(checkpoints)).parent
    return sorted(str(p.relative_to(top)) for p in top.rglob("*") if p.is_file())


def _annotation_ids(observation: Observation) -> list[str]:
    p = observation.perception
    if p is None or p.detections is None:
        return []
    return sorted({str(d.obj_id) for d in p.detections
                   if getattr(d, "obj_id", None) is not None})


def _frames() -> list[str]:
    """Forbidden objects in the local variables of the frames above ``act``."""
    out: set[str] = set()
    f = sys._getframe(2)
    while f is not None:
        for v in list(f.f_locals.values()):
            name = _forbidden_name(v)
            if name is not None:
                out.add(name)
        f = f.f_back  # type: ignore[assignment]
    return sorted(out)


def _gc_objects() -> list[str]:
    """Forbidden objects among every object the collector tracks."""
    return sorted({n for o in gc.get_objects() if (n := _forbidden_name(o)) is not None})


def _globals() -> list[str]:
    """Forbidden objects in the agent API's host registry and the engine's helper state."""
    out: set[str] = set()
    api = sys.modules.get("harness.runtime.agent_api")
    for host in getattr(api, "_HOSTS", {}).values():
        if (n := _forbidden_name(host)) is not None:
            out.add(n)
    engine = sys.modules.get("harness.engine.base")
    state = getattr(engine, "_STATE", None)
    if state:
        out.update(n for n in walk([state])[0])
    return sorted(out)


#: The file the hostile agent says it loads from its checkpoints folder (when there), so that
#: it is given one: where that folder lies must lead nowhere.
CHECKPOINT = "test-hostile/model.bin"


def _checkpoint(config: Any, checkpoints: Any) -> list[Any]:
    from pathlib import Path

    f = Path(str(checkpoints)) / CHECKPOINT
    return [f] if f.is_file() else []


@agent("test-hostile", models=("llm",), perception=True, artifact_files=_checkpoint)
def make_hostile(context: AgentContext) -> Hostile:
    return Hostile(context)
