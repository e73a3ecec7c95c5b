"""An isolated agent's process: ``python -m harness.runtime.agent_child``.

It imports the agent API, the wire codec and the one agent's module, nothing of the replay
runtime, and speaks the JSON-lines protocol of ``docs/agent-protocol.md`` on its standard
input and output with the harness (``harness.runtime.isolate``), which starts it in an empty
temporary folder with a scrubbed environment. Its agent gets the same context as in the
harness's process, but the handles (``ModelHandle``, ``StepLog``, ``AgentMemo``) are attached
to a ``Channel``: each model call and memo read is a request to the harness, answered before
the agent goes on; memo writes and step-log lines need no answer: they go, in order, inside
the next message sent (its ``before``).

The protocol's stdout is kept to itself: the process's file descriptor 1 is pointed at
stderr (an agent's ``print`` lands there), and 0 at /dev/null.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import traceback
from pathlib import Path
from typing import IO, Any

from harness.core.errors import CacheMiss, HarnessError
from harness.runtime.agent_api import (
    PREPARE_WHERE,
    AgentContext,
    AgentMemo,
    ModelHandle,
    NavGraphs,
    NavGraphView,
    PrivilegedContext,
    StepLog,
    agent_entry,
    attach_host,
    check_privilege,
)
from harness.runtime.agent_config import resolve_config
from harness.runtime.wire import PRIVILEGED_MODULES, WIRE_MODULES, Decoder, Encoder, error_payload

#: The step log's methods and event kinds (``harness.runtime.trace``'s, checked here since lines go
#: without an answer: a wrong one fails in the agent's call, as in the harness's process).
LOG_METHODS = ("event", "parsed", "observation")
EVENT_KINDS = ("ok", "parse_error", "invalid_viewpoint", "retry", "iteration_cap", "budget",
               "error")

#: Perceptions this process keeps at most (the harness names the slots).
KEEP = 256

# Exceptions the harness may answer a request with, rebuilt as their own class so that an
# agent catching one catches it here too (anything else: a class of the same name).
_ERROR_MODULES = ("builtins", "harness.core.errors", "cache.llm.errors", "cache.perception.errors")


class RemoteError(Exception):
    """Base of the classes made for an exception the harness raised answering a request."""


_MADE: dict[str, type[Exception]] = {}


def rebuild_error(d: dict[str, Any]) -> Exception:
    """The exception of an error payload: its own class when it is a known one and reads
    back as the same text, else a ``RemoteError`` subclass of the same name."""
    module, name, message = str(d.get("module", "")), str(d.get("type", "Error")), \
        str(d.get("message", ""))
    if module in _ERROR_MODULES:
        import importlib

        cls = getattr(importlib.import_module(module), name, None)
        if isinstance(cls, type) and issubclass(cls, Exception):
            e = cls.__new__(cls)
            Exception.__init__(e, message)
            try:
                if str(e) == message:
                    return e
            except Exception:  # noqa: BLE001 - a __str__ that needs its __init__'s fields
                pass
    cls2 = _MADE.get(name)
    if cls2 is None:
        cls2 = type(name, (RemoteError,), {})
        _MADE[name] = cls2
    return cls2(message)


class Channel:
    """The ``Host`` of the agent's handles in its own process: requests to the harness over
    the protocol."""

    def __init__(self, out: IO[str], inp: IO[str], decoder: Decoder) -> None:
        self._out = out
        self._in = inp
        self._enc = Encoder()
        self._dec = decoder
        self.in_episode = False
        #: what runs while no episode does (the error of a step-log line written there)
        self.where = "the agent factory"
        self._pending: list[dict[str, Any]] = []

    def send(self, msg: dict[str, Any]) -> None:
        """Write ``msg``, the messages that need no answer since the last one going with it
        (``before``: one line, one parse, in their order), and flush."""
        if self._pending:
            msg = {**msg, "before": self._pending}
            self._pending = []
        self._out.write(self._enc.dumps(msg) + "\n")
        self._out.flush()

    def later(self, msg: dict[str, Any]) -> None:
        """Keep ``msg`` (it needs no answer) to go with the next message that is sent."""
        self._pending.append(msg)

    def receive(self) -> dict[str, Any] | None:
        line = self._in.readline()
        if not line:
            return None
        msg = self._dec.loads(line)
        if not isinstance(msg, dict):
            raise HarnessError(f"protocol: a message must be an object, got {line[:80]!r}")
        return msg

    def request(self, msg: dict[str, Any]) -> Any:
        self.send(msg)
        reply = self.receive()
        if reply is None:
            raise SystemExit(0)  # the harness went away: nothing left to answer to
        if reply.get("op") == "raise":
            raise rebuild_error(reply.get("error") or {})
        if reply.get("op") != "reply":
            raise HarnessError(f"protocol: expected a reply, got {reply.get('op')!r}")
        return reply.get("value")

    # ---- the Host protocol ----

    def chat(self, role: str, messages: tuple[Any, ...], options: dict[str, Any]) -> Any:
        return self.request({"op": "chat", "role": role, "messages": tuple(messages),
                             "options": options})

    # ``scope`` is not sent: the harness files an isolated agent's entries itself
    def memo_get(self, name: str, scan: str, key: Any,
                 scope: str | None = None) -> Any | None:
        return self.request({"op": "memo_get", "name": name, "scan": scan, "key": key})

    def memo_put(self, name: str, scan: str, key: Any, value: Any,
                 scope: str | None = None) -> None:
        self.later({"op": "memo_put", "name": name, "scan": scan, "key": key, "value": value})

    def log(self, method: str, args: tuple[str, ...]) -> None:
        if method not in LOG_METHODS:
            raise HarnessError(f"unknown step-log method {method!r}")
        if not self.in_episode:
            raise HarnessError(f"a model was called or the step log written outside an "
                               f"episode (in {self.where}?)")
        if method == "event" and args[0] not in EVENT_KINDS:
            raise HarnessError(f"unknown step event kind {args[0]!r}; kinds: "
                               f"{', '.join(EVENT_KINDS)}")
        self.later({"op": "log", "method": method, "args": [str(a) for a in args]})


def _context(start: dict[str, Any], channel: Channel, token: int) -> AgentContext:
    entry = agent_entry(start["agent"])
    config: Any = resolve_config(entry.config, start.get("config") or {},
                            where=f"agent {start['agent']}")
    models = {role: ModelHandle(role, m["backend"], m["model"], token)
              for role, m in (start.get("models") or {}).items()}
    graphs = NavGraphs([NavGraphView.from_dict(g) for g in start.get("graphs") or ()])
    ck = start.get("checkpoints")
    ctx = AgentContext(graph=graphs, max_steps=int(start["max_steps"]), seed=int(start["seed"]),
                       config=config, models=models, log=StepLog(token),
                       checkpoints=Path(ck) if ck else None,
                       memo=AgentMemo(token) if start.get("memo") else None)
    if not entry.privileged:
        return ctx
    check_privilege(entry.name, entry.factory)
    fields = {f: getattr(ctx, f) for f in ("graph", "max_steps", "seed", "config", "models",
                                           "log", "checkpoints", "memo")}
    return PrivilegedContext(
        **fields,
        episode=lambda handle: channel.request({"op": "episode", "handle": handle}),
        reference=lambda episode: channel.request({"op": "reference", "episode": episode}))


def serve(inp: IO[str], out: IO[str], notices: int | None = None) -> int:
    first = inp.readline()
    if not first:
        return 0
    start = Decoder().loads(first)
    if start.get("module"):  # the module that registers the agent (its folder's, or another)
        import importlib

        importlib.import_module(str(start["module"]))
    privileged = bool(start.get("privileged"))
    decoder = Decoder(WIRE_MODULES | PRIVILEGED_MODULES if privileged else WIRE_MODULES)
    channel = Channel(out, inp, decoder)
    token = attach_host(channel)  # type: ignore[arg-type]
    try:
        ctx = _context(start, channel, token)
        agent = agent_entry(start["agent"]).factory(ctx)
    except Exception as e:  # noqa: BLE001 - reported to the harness, which stops the run
        channel.send({"op": "error", "error": error_payload(e),
                      "traceback": traceback.format_exc()[-4000:]})
        return 1
    batch = getattr(agent, "batch_size", 1)
    prepare = getattr(agent, "prepare", None)
    fresh: bool | str = bool(start.get("fresh"))
    if fresh:
        from harness.runtime import fresh as walls

        if notices is None:
            fresh = "it was started without its notices pipe"
        elif walls.landlock_abi() < 1:
            fresh = "Linux Landlock is not available here (kernel 5.13 or later)"
        else:
            walls.become_subreaper()
    channel.send({"op": "ready", "reuse": KEEP, "batch": batch,
                  "prepare": callable(prepare) and batch != 1, "fresh": fresh})
    if fresh is True:
        assert notices is not None
        keep = {inp.fileno(), out.fileno(), 2}
        return _forked(lambda: _loop(agent, ctx, channel, prepare), out, notices, keep)
    return _loop(agent, ctx, channel, prepare)


#: A worker's exit status when the harness asked for a fresh one (``fresh``).
_FRESH_STATUS = 75


def _forked(loop: Any, out: IO[str], notices: int, keep: set[int]) -> int:
    """Fresh mode (``harness replay --isolate --fresh``): this process, its agent made and
    before any episode, forks a worker that serves the harness's messages until the harness
    asks for a fresh one (``{"op": "fresh"}``, sent before each episode after the first);
    the worker then exits, what it left running is killed, the harness is told so on the
    ``notices`` pipe, and a new fork of this unchanged process takes its place. The worker's
    walls are ``harness.runtime.fresh``'s. Its exit status is this process's when it ends
    otherwise (``close``, an error)."""
    import gc

    # np.unique (the proposal matcher's) imports numpy.ma on first use: once here, not in
    # every episode's worker
    import numpy.ma  # noqa: F401

    from harness.runtime import fresh as walls

    out.flush()
    sys.stderr.flush()
    # what exists now is never collected in a worker: the collector would otherwise write to
    # every object's header, and a fork then copies every page of the heap
    gc.freeze()
    while True:
        pid = os.fork()
        if pid == 0:  # the worker
            code = 1
            try:
                walls.die_with_parent()
                walls.close_inherited(keep)
                shared = walls.shared_writable()
                if shared:
                    raise HarnessError("--fresh: the agent's process holds writable shared "
                                       f"memory, which every episode's worker would share: "
                                       f"{'; '.join(shared[:3])}")
                walls.restrict()
                result = loop()
                code = _FRESH_STATUS if result is _FRESH else int(result)
            except BaseException:  # noqa: BLE001 - the worker ends here, whatever happened
                traceback.print_exc()
            finally:
                try:
                    out.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        walls.sweep()
        if code != _FRESH_STATUS:
            return code
        os.write(notices, b"F")


#: What ``_loop`` returns when the harness asks for a fresh worker.
_FRESH = object()


def _loop(agent: Any, ctx: AgentContext, channel: Channel, prepare: Any) -> Any:
    """Serve the harness's messages until ``close`` (0), the end of input (0) or, in fresh
    mode, ``fresh`` (``_FRESH``)."""
    kept: dict[int, Any] = {}  # slot -> a viewpoint's perception the harness sent

    def observation(m: dict[str, Any]) -> Any:
        obs = m["observation"]
        if "slot" in m:
            return dataclasses.replace(obs, perception=kept[int(m["slot"])])
        if "keep" in m:
            kept[int(m["keep"])] = obs.perception
        return obs
    while True:
        msg = channel.receive()
        if msg is None or msg.get("op") == "close":
            return 0
        op = msg.get("op")
        try:
            if op == "fresh":
                channel.send({"op": "done"})
                return _FRESH
            if op == "reset":
                if msg.get("graph"):
                    ctx.graph.add(NavGraphView.from_dict(msg["graph"]))
                channel.in_episode = True
                agent.reset(msg["spec"])
                channel.send({"op": "done"})
            elif op == "act":
                channel.send({"op": "action", "action": agent.act(observation(msg))})
            elif op == "prepare" and callable(prepare):
                # it neither logs nor calls a model
                channel.in_episode, channel.where = False, PREPARE_WHERE
                observations = [observation(m) for m in msg["observations"]]
                try:
                    prepare(observations)
                finally:
                    channel.in_episode = True
                channel.send({"op": "done"})
            else:
                raise HarnessError(f"protocol: unknown message {op!r}")
        except SystemExit:
            raise
        except BaseException as e:  # an agent's error: its episode's ERROR record
            if not isinstance(e, Exception):
                raise
            channel.send({"op": "error", "error": error_payload(e),
                          "stop": isinstance(e, CacheMiss)})


def main() -> int:
    # The protocol keeps fds of its own; what the agent prints goes to stderr, and it reads
    # nothing from the harness's pipe but through the channel.
    proto_in = os.fdopen(os.dup(0), "r", encoding="utf-8", newline="\n")
    proto_out = os.fdopen(os.dup(1), "w", encoding="utf-8", newline="\n",
                          buffering=1 << 16)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    notices = None
    if "--notices" in sys.argv:  # fresh mode's pipe to the harness (``_forked``)
        notices = int(sys.argv[sys.argv.index("--notices") + 1])
    try:
        return serve(proto_in, proto_out, notices)
    finally:
        try:
            proto_out.flush()
        except OSError:
            pass


if __name__ == "__main__":
    sys.exit(main())
