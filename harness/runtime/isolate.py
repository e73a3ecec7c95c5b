"""Isolated agents: the harness's side of the JSON-lines protocol (``docs/agent-protocol.md``).

``IsolatedAgent`` is an ``Agent`` the replay uses in place of the agent itself: it starts the
agent's process once (per run, or per worker), sends it ``start``, then one ``reset`` per
episode and one ``act`` per step, and while a message waits for its answer it serves the
agent's requests through the handles of the agent's own context (``AgentContext``): a model
call goes to its ``ModelHandle``, so the run's host records, caches and replays it exactly
as in the harness's process; memo reads and writes to its ``AgentMemo``; step-log lines to
its ``StepLog``. A cache miss met while answering stops the run there, as in-process.

Two kinds of process speak it:

- a built-in agent (``harness replay --isolate``): ``python -m harness.runtime.agent_child`` in an
  empty temporary folder, with a scrubbed environment (``child_env``: no ``HARNESS_*``
  variables, HOME the temporary folder, PYTHONPATH only the roots of the harness and of the
  agent's module) and, for an agent that loads trained files, a private copy of only those
  files as its checkpoints folder (``AgentEntry.artifact_files``);
- an external command (``harness replay --agent-cmd CMD``): the agent ``external`` here, whose
  config holds the command (so it is in the run id); ``agents/external/client.py`` is a
  reference client with no harness import.

An agent's exception in its process becomes its episode's ERROR record with the same text
(``Type: message``) as in-process; a process that dies stops the run with an
``AgentProcessError`` that names the agent, the episode's handle and its stderr's last lines.
"""

from __future__ import annotations

import os
import select
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

from harness.core.errors import AgentProcessError, CacheMiss, HarnessError
from harness.runtime.agent_api import (
    AgentContext,
    AgentEntry,
    EpisodeSpec,
    PrivilegedContext,
    agent,
)
from harness.runtime.env import Action, Observation
from harness.runtime.wire import PRIVILEGED_MODULES, WIRE_MODULES, Decoder, Encoder, error_payload

#: Protocol version, sent in ``start`` (bumped when a message changes).
PROTOCOL_VERSION = 1
#: Environment variables a child keeps (beside those set for it): what Python and a shell need.
KEEP_ENV = ("PATH", "LANG", "LC_ALL", "LC_CTYPE", "TZ", "SYSTEMROOT")
#: Thread settings the harness's processes run under (``harness.engine.thread_env``): kept, so
#: an agent's numerics (torch's reductions) run as they would in-process.
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
              "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "TOKENIZERS_PARALLELISM")
#: How much of a dead process's stderr an error shows.
STDERR_TAIL = 3000
#: Perceptions a process is asked to keep (by viewpoint), and with their images.
KEEP_PERCEPTIONS = 256
KEEP_WITH_IMAGES = 8
#: Seconds a child is given to leave after ``close`` before it is killed.
CLOSE_TIMEOUT = 5.0


def _remote_error(name: str, message: str) -> Exception:
    """An exception whose ``f"{type(e).__name__}: {e}"`` is the agent's own error text."""
    cls = _REMOTE.get(name)
    if cls is None:
        cls = type(name, (IsolatedAgentError,), {})
        _REMOTE[name] = cls
    return cls(message)


class IsolatedAgentError(Exception):
    """Base of the classes made for an isolated agent's exceptions (named as the agent's)."""


_REMOTE: dict[str, type[Exception]] = {}


def child_env(home: Path, pythonpath: list[str] | None) -> dict[str, str]:
    """A child's environment: only ``KEEP_ENV`` and ``THREAD_ENV`` of this one, HOME and
    TMPDIR its own folder, PYTHONPATH ``pythonpath`` (none when None)."""
    env = {k: os.environ[k] for k in (*KEEP_ENV, *THREAD_ENV) if k in os.environ}
    env.setdefault("PATH", os.defpath)
    env.update(HOME=str(home), TMPDIR=str(home), PYTHONDONTWRITEBYTECODE="1")
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(pythonpath))
    return env


def module_root(module: str) -> str:
    """The folder to put on PYTHONPATH for ``module`` to import (above its top package)."""
    import importlib.util

    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise HarnessError(f"cannot find module {module} to run it isolated")
    path = Path(spec.origin).resolve()
    for _ in range(module.count(".") + (1 if path.name == "__init__.py" else 0) + 1):
        path = path.parent
    return str(path)


#: prctl(2)'s PR_SET_DUMPABLE.
_PR_SET_DUMPABLE = 4


def _undumpable() -> bool:
    """Make this (the harness's) process non-dumpable, as it starts an agent's process: then
    another process of the same user that is not root (the agent's) cannot read its
    ``/proc/<pid>/`` environ, cwd, fd links, maps or memory, which name the cache, the world
    and the partial run's files. Linux only; False where prctl is not there. Root reads them
    regardless (``docs/isolation.md``: run the agent as another user)."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return bool(libc.prctl(_PR_SET_DUMPABLE, 0, 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


class _Tail:
    """The end of what a process writes to its stderr, read from a pipe by a thread here. A
    file would do, but a process can read back a file it writes (through ``/proc/self/fd``),
    and in fresh mode one episode's worker would leave notes there for the next."""

    def __init__(self) -> None:
        self._read, self.write = os.pipe()
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._drain, name="agent-stderr", daemon=True)

    def started(self) -> None:
        """The process holds the write end now: close this process's copy, start reading."""
        os.close(self.write)
        self._thread.start()

    def _drain(self) -> None:
        try:
            while chunk := os.read(self._read, 1 << 16):
                with self._lock:
                    self._buf += chunk
                    if len(self._buf) > 4 * STDERR_TAIL:
                        del self._buf[:-2 * STDERR_TAIL]
        finally:
            os.close(self._read)

    def text(self, wait: float = 0.0) -> str:
        """Its last ``STDERR_TAIL`` bytes (``wait``: seconds to wait for the process's end of
        the pipe first, when it has ended)."""
        if wait and self._thread.is_alive():
            self._thread.join(wait)
        with self._lock:
            return bytes(self._buf[-STDERR_TAIL:]).decode("utf-8", "replace").strip()


def _pin_together(child: int) -> set[int] | None:
    """Put this process and ``child`` on one CPU (the lowest this process may use) and return
    the CPUs this process had, to restore at the end; None where the OS has no affinity
    call. The two take turns, one message at a time: on one CPU each hand-over is a switch
    between two processes, not a wake-up of another CPU (the isolate benchmark: about 0.8x
    the time of the two unpinned; docs/isolation.md)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    try:
        had = os.sched_getaffinity(0)
        one = {min(had)}
        os.sched_setaffinity(child, one)
        os.sched_setaffinity(0, one)
    except OSError:
        return None
    return had


def _shutdown(proc: subprocess.Popen[str], files: list[IO[Any]], folder: str,
              restore: set[int] | None = None, notices: int | None = None) -> None:
    if restore is not None:
        try:
            os.sched_setaffinity(0, restore)
        except OSError:
            pass
    try:
        if proc.poll() is None:
            try:
                assert proc.stdin is not None
                proc.stdin.write('{"op":"close"}\n')
                proc.stdin.flush()
            except (OSError, ValueError):
                pass
            try:
                proc.wait(CLOSE_TIMEOUT)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    finally:
        for f in files:
            try:
                f.close()
            except OSError:
                pass
        if notices is not None:
            try:
                os.close(notices)
            except OSError:
                pass
        shutil.rmtree(folder, ignore_errors=True)


class IsolatedAgent:
    """An agent in a process of its own, behind the ``Agent`` protocol (see the module doc).

    name: the agent's name in messages. argv: the process's command. context: the agent's
    context in this process (its handles serve the agent's requests). config: the agent's
    config values sent in ``start``. folder: the process's private folder (removed on
    close); cwd: its working folder inside it. checkpoints: the ``checkpoints`` sent.
    """

    def __init__(self, name: str, argv: list[str], context: AgentContext, *,
                 config: dict[str, Any], folder: Path, cwd: Path, env: dict[str, str],
                 checkpoints: Path | None = None, module: str | None = None,
                 pin: bool = False, fresh: bool = False) -> None:
        self.name = name
        #: Fresh mode: each episode in a fresh fork of the agent's process (``agent_child.
        #: _forked``), memo entries scoped to the episode.
        self.fresh = fresh
        #: Whether the current worker has been acted on (the next reset asks for a fresh one).
        self._used = False
        #: The episode whose messages are being served (fresh mode scopes memo keys by it).
        self._episode: str | None = None
        self.context = context
        self.privileged = isinstance(context, PrivilegedContext)
        modules = WIRE_MODULES | PRIVILEGED_MODULES if self.privileged else WIRE_MODULES
        # a built-in agent's process decodes with this codec, so a lookup's detections and
        # masks go to it as their packed rows; an external command gets them as documented
        self._enc = Encoder(packed=module is not None)
        self._dec = Decoder(modules)
        self._sent_graphs: set[str] = set()
        self._where = "start"
        self._stderr = _Tail()
        #: What was read from the process's stdout and not yet taken as a line (it is read
        #: here, by os.read, so that nothing it wrote is ever out of sight: ``_fresh_worker``).
        self._rbuf = bytearray()
        #: Fresh mode: the read end of the pipe on which the forking process says that an
        #: episode's worker and what it started are gone (``harness.runtime.fresh``).
        self._notices: int | None = None
        pass_fds: tuple[int, ...] = ()
        if fresh:
            self._notices, notices_w = os.pipe()
            pass_fds = (notices_w,)
            argv = [*argv, "--notices", str(notices_w)]
        try:
            _undumpable()
            self._proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          stderr=self._stderr.write, cwd=cwd, env=env,
                                          text=True,
                                          encoding="utf-8", bufsize=1 << 16, close_fds=True,
                                          pass_fds=pass_fds)
        except OSError as e:
            if self._notices is not None:
                os.close(self._notices)
                os.close(pass_fds[0])
            os.close(self._stderr.write)
            shutil.rmtree(folder, ignore_errors=True)
            raise HarnessError(f"agent {name}: cannot start `{shlex.join(argv)}`: {e}") from None
        self._stderr.started()
        if pass_fds:
            os.close(pass_fds[0])
        restore = _pin_together(self._proc.pid) if pin else None
        self._closer = weakref.finalize(self, _shutdown, self._proc,
                                        [], str(folder), restore, self._notices)
        graphs = [context.graph[s].to_dict() for s in context.graph]
        self._sent_graphs.update(context.graph)
        self._start_graphs = frozenset(self._sent_graphs)
        start = {"op": "start", "protocol": PROTOCOL_VERSION, "agent": name,
                 "module": module, "config": config, "seed": context.seed,
                 "max_steps": context.max_steps,
                 "models": {r: {"backend": h.backend, "model": h.model}
                            for r, h in context.models.items()},
                 "graphs": graphs, "checkpoints": str(checkpoints) if checkpoints else None,
                 "memo": context.memo is not None, "privileged": self.privileged,
                 **({"fresh": True} if fresh else {})}
        # Its answer is read at the first reset: the process imports the agent and builds it
        # while this one opens the perception cache and selects the episodes.
        self._send(start)
        self._ready = False
        self._reuse = 0
        self._batch = 1
        self._prepares = False
        #: (scan, viewpoint) -> the slot the process keeps that viewpoint's perception in, most
        #: recently used last (``_reuse``: how many it keeps; 0 for a process that keeps none)
        self._slots: OrderedDict[tuple[str, str], int] = OrderedDict()

    def wait_ready(self) -> None:
        """Read the answer to ``start``: ``ready``, or the factory's error (which stops the
        run: ``AgentProcessError``)."""
        if self._ready:
            return
        reply = self._exchange(None)
        if reply.get("op") == "error":
            err = reply.get("error") or {}
            trace = str(reply.get("traceback") or "").rstrip()
            self.close()
            raise AgentProcessError(f"agent {self.name} failed to start in its process: "
                                    f"{err.get('type')}: {err.get('message')}"
                                    + (f"\n{trace}" if trace else ""))
        if reply.get("op") != "ready":
            raise AgentProcessError(self._died(f"answered {reply.get('op')!r} to start"))
        self._reuse = max(0, int(reply.get("reuse") or 0))
        batch = reply.get("batch", 1)
        if not isinstance(batch, int) or isinstance(batch, bool) or batch < 1:
            raise AgentProcessError(self._died(f"said batch {batch!r} in ready (a positive "
                                               "integer)"))
        self._batch = batch
        self._prepares = bool(reply.get("prepare"))
        if self.fresh and reply.get("fresh") is not True:
            why = reply.get("fresh")
            self.close()
            raise HarnessError(f"agent {self.name}: --fresh cannot keep its episodes apart: "
                               + (why if isinstance(why, str) else "its process did not say "
                                  "fresh in ready"))
        self._ready = True

    @property
    def batch_size(self) -> int:
        """How many episodes the agent plays in lockstep (its process says so in ``ready``)."""
        self.wait_ready()
        return self._batch

    # ---- the Agent protocol ----

    def reset(self, spec: EpisodeSpec) -> None:
        self.wait_ready()
        if self.fresh and self._used:
            # a fresh worker: nothing of the one before reaches it, nor what it was sent
            self._where = f"fresh process for episode {spec.handle}"
            self._answer(self._exchange({"op": "fresh"}), "done")
            self._fresh_worker()
            self._slots.clear()
            self._enc.forget()
            self._sent_graphs = set(self._start_graphs)
        self._used = True
        self._episode = spec.handle
        self._where = f"reset of episode {spec.handle}"
        graph = None
        if spec.scan not in self._sent_graphs and spec.scan in self.context.graph:
            graph = self.context.graph[spec.scan].to_dict()
            self._sent_graphs.add(spec.scan)
        self._answer(self._exchange({"op": "reset", "spec": spec, "graph": graph}), "done")

    def prepare(self, observations: Sequence[Observation]) -> None:
        """A lockstep round's observations (``Agent``), each with its perception kept or
        named by slot as ``act`` sends it."""
        if not self._prepares:
            return
        self._where = f"prepare of {len(observations)} episodes"
        entries = []
        for obs in observations:
            m = self._act_message(obs)
            del m["op"]
            entries.append(m)
        self._answer(self._exchange({"op": "prepare", "observations": entries}), "done")

    def act(self, observation: Observation) -> Action:
        self._episode = observation.handle
        self._where = f"step {observation.step} of episode {observation.handle}"
        reply = self._answer(self._exchange(self._act_message(observation)), "action")
        action = reply.get("action")
        if not isinstance(action, Action):
            raise TypeError(f"agent {self.name} answered act with {type(action).__name__}, "
                            "not an Action")
        return action

    def _act_message(self, obs: Observation) -> dict[str, Any]:
        """``act``; a viewpoint's perception is sent once while the process keeps it (the
        same run reads the same perception for a viewpoint each time), then by its slot."""
        p = obs.perception
        if p is None or not self._reuse:
            return {"op": "act", "observation": obs}
        key = (obs.scan, obs.viewpoint)
        slot = self._slots.get(key)
        if slot is not None:
            self._slots.move_to_end(key)
            return {"op": "act", "observation": replace(obs, perception=None), "slot": slot}
        # viewpoints with their images are kept a few at a time (36 encoded images each)
        cap = min(self._reuse, KEEP_WITH_IMAGES if p.images is not None else KEEP_PERCEPTIONS)
        if len(self._slots) >= cap:
            _, slot = self._slots.popitem(last=False)
        else:
            slot = len(self._slots)
        self._slots[key] = slot
        return {"op": "act", "observation": obs, "keep": slot}

    def close(self) -> None:
        """End the process (``close``, then a kill if it stays) and remove its folder."""
        self._closer()

    # ---- the exchange ----

    def _answer(self, reply: dict[str, Any], op: str) -> dict[str, Any]:
        if reply.get("op") == "error":
            err = reply.get("error") or {}
            message = str(err.get("message", ""))
            if reply.get("stop"):
                raise CacheMiss(message)
            raise _remote_error(str(err.get("type", "Error")), message)
        if reply.get("op") != op:
            raise AgentProcessError(self._died(f"answered {reply.get('op')!r} where {op!r} "
                                               "was due"))
        return reply

    def _fresh_worker(self) -> None:
        """Wait until the forking process says the old worker and what it started are gone;
        then anything unread from the process was written by that worker after its episode
        ended (a reply or request ahead of the next episode's messages): an error."""
        assert self._notices is not None
        if not select.select([self._notices], [], [], CLOSE_TIMEOUT)[0]:
            raise AgentProcessError(self._died(f"kept its episode's worker past the episode: "
                                               f"it did not end within {CLOSE_TIMEOUT:g} s "
                                               "of being asked (--fresh)"))
        if os.read(self._notices, 1) != b"F":
            raise AgentProcessError(self._died("ended before its next episode's worker"))
        if self._rbuf or select.select([self._out_fd()], [], [], 0)[0]:
            pending = bytes(self._rbuf[:200]) or os.read(self._out_fd(), 200)
            raise AgentProcessError(self._died(f"wrote after its episode ended (--fresh): "
                                               f"{pending!r}"))

    def _out_fd(self) -> int:
        stdout = self._proc.stdout
        assert stdout is not None
        return stdout.fileno()

    def _readline(self) -> str:
        """One line from the process ("" at its end), read from the descriptor itself."""
        buf, fd = self._rbuf, self._out_fd()
        while True:
            end = buf.find(b"\n")
            if end < 0 and self._notices is not None:
                # fresh mode: a worker that ends before it answers (its forking process then
                # says so, ahead of any answer) would leave both sides waiting
                ready = select.select([fd, self._notices], [], [])[0]
                if fd not in ready:
                    raise AgentProcessError(self._died("started another episode's worker "
                                                       "without being asked (--fresh)"))
            chunk = b"" if end >= 0 else os.read(fd, 1 << 16)
            if end < 0 and chunk:
                buf += chunk
                continue
            cut = end + 1 if end >= 0 else len(buf)
            line = bytes(buf[:cut])
            del buf[:cut]
            try:
                return line.decode("utf-8")
            except UnicodeDecodeError:
                raise AgentProcessError(self._died(f"wrote a line that is not UTF-8: "
                                                   f"{line[:200]!r}")) from None

    def _send(self, msg: dict[str, Any]) -> None:
        stdin = self._proc.stdin
        assert stdin is not None
        try:
            stdin.write(self._enc.dumps(msg) + "\n")
            stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            raise AgentProcessError(self._died("stopped reading")) from None

    def _exchange(self, msg: dict[str, Any] | None) -> dict[str, Any]:
        """Send ``msg`` (None: nothing); serve the agent's requests until its answer comes;
        return it."""
        if msg is not None:
            self._send(msg)
        while True:
            line = self._readline()
            if not line:
                raise AgentProcessError(self._died("ended"))
            try:
                got = self._dec.loads(line)
            except ValueError as e:  # WireError included
                raise AgentProcessError(self._died(f"wrote a line that is not a protocol "
                                                   f"message ({e}): {line[:200]!r}")) from None
            if not isinstance(got, dict):
                raise AgentProcessError(self._died(f"wrote {line[:200]!r}"))
            before = got.get("before")
            if before is not None:
                self._serve_before(before)
            op = got.get("op")
            if op in ("log", "memo_put"):
                self._serve(op, got)
                continue
            if op in ("chat", "memo_get", "episode", "reference"):
                try:
                    value = self._serve(op, got)
                except CacheMiss:
                    raise  # stops the run, as in-process
                except Exception as e:  # noqa: BLE001 - the agent's call raises it
                    self._send({"op": "raise", "error": error_payload(e)})
                    continue
                self._send({"op": "reply", "value": value})
                continue
            return got

    def _serve_before(self, before: Any) -> None:
        """The messages that need no answer, sent inside the next one (``before``), in order."""
        if not isinstance(before, list):
            raise AgentProcessError(self._died(f"sent a 'before' that is not a list: "
                                               f"{str(before)[:200]!r}"))
        for m in before:
            op = m.get("op") if isinstance(m, dict) else None
            if op not in ("log", "memo_put"):
                raise AgentProcessError(self._died(f"sent {op!r} inside 'before' (only log "
                                                   "and memo_put go there)"))
            self._serve(op, m)

    def _memo(self) -> Any:
        """The memo the agent's requests go to: in fresh mode filed within the current
        episode (an entry one episode writes is read only by the same episode, in this run
        or another, and no key the agent sends reaches it: the scope is not part of the key;
        the memo is then no path from one episode to the next)."""
        memo = self.context.memo
        if memo is None or not self.fresh:
            return memo
        if self._episode is None:
            raise HarnessError("--fresh: a memo request outside any episode")
        return memo.within(f"episode {self._episode}")

    def _serve(self, op: str, m: dict[str, Any]) -> Any:
        ctx = self.context
        if op == "log":
            method = m.get("method")
            if method not in ("event", "parsed", "observation"):
                raise AgentProcessError(self._died(f"wrote step-log method {method!r}"))
            getattr(ctx.log, str(method))(*[str(a) for a in m.get("args") or ()])
            return None
        if op == "chat":
            role = str(m.get("role"))
            handle = ctx.models.get(role)
            if handle is None:
                raise HarnessError(f"this agent has no model role {role!r} (roles: "
                                   f"{', '.join(ctx.models) or 'none'})")
            return handle.chat(tuple(m.get("messages") or ()), **dict(m.get("options") or {}))
        if op == "memo_get":
            memo = self._memo()
            return None if memo is None else memo.get(m["name"], m["scan"], m["key"])
        if op == "memo_put":
            memo = self._memo()
            if memo is not None:
                memo.put(m["name"], m["scan"], m["key"], m["value"])
            return None
        if not isinstance(ctx, PrivilegedContext) or ctx.episode is None \
                or ctx.reference is None:
            raise HarnessError(f"agent {self.name} is not privileged: no {op}")
        if op == "episode":
            return ctx.episode(str(m["handle"]))
        return ctx.reference(m["episode"])

    def _died(self, what: str) -> str:
        status = self._proc.poll()
        if status is None and what == "ended":
            try:
                status = self._proc.wait(CLOSE_TIMEOUT)
            except subprocess.TimeoutExpired:
                pass
        tail = self._stderr.text(wait=1.0 if status is not None else 0.0)
        state = f"exit status {status}" if status is not None else "still running"
        return (f"isolated agent {self.name}: its process {what} during the {self._where} "
                f"({state}); its stderr ends with:\n{tail or '(nothing)'}")


# ---- built-in agents, isolated ---------------------------------------------------------------


def private_checkpoints(entry: AgentEntry, config: Any, checkpoints: Path | None,
                        folder: Path) -> Path | None:
    """A copy, under ``folder``, of only the files the agent loads from ``checkpoints``
    (``entry.artifact_files``), at the same places relative to it; None when the agent loads
    none. A file named outside ``checkpoints`` (an explicit path in the config) is not copied:
    the agent's process reads it where its config names it."""
    if checkpoints is None:
        return None
    files = entry.artifact_files(config, checkpoints)
    if not files:
        return None
    dest = folder / "checkpoints"
    dest.mkdir(parents=True)
    base = checkpoints.resolve()
    for f in files:
        try:
            rel = Path(f).resolve().relative_to(base)
        except ValueError:
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dest / rel)
    return dest


def isolated(entry: AgentEntry, config: Any, config_values: dict[str, Any],
             context: AgentContext, pin: bool = False, fresh: bool = False) -> IsolatedAgent:
    """``entry``'s agent in a process of its own (``python -m harness.runtime.agent_child``);
    ``pin``: this process and the agent's share one CPU while it runs (a replay that runs
    in this process alone, one worker: ``_pin_together``)."""
    import harness

    folder = Path(tempfile.mkdtemp(prefix=f"vlnnf-agent-{entry.name}-"))
    try:
        cwd = folder / "work"
        cwd.mkdir()
        ck = private_checkpoints(entry, config, context.checkpoints, folder)
        module = entry.factory.__module__
        roots = [str(Path(harness.__file__).resolve().parent.parent), module_root(module)]
        env = child_env(folder, roots)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return IsolatedAgent(entry.name, [sys.executable, "-m", "harness.runtime.agent_child"], context,
                         config=config_values, folder=folder, cwd=cwd, env=env,
                         checkpoints=ck, module=module, pin=pin, fresh=fresh)


# ---- an external command ---------------------------------------------------------------------


@dataclass(frozen=True)
class ExternalConfig:
    """The external agent (``--agent-cmd``).

    command: the command line that starts the agent's process (split as a shell would; a
        word naming a file relative to the harness's working folder is made absolute, since
        the process runs in an empty folder of its own). It is part of the run id.
    images: whether observations carry the view images (they need ``--perception``).
    """

    command: str = ""
    images: bool = False


def external_argv(command: str) -> list[str]:
    """``command`` split, its words that name an existing file relative to this process's
    working folder made absolute (the first word only when it holds a separator, so that
    ``python`` stays a PATH lookup)."""
    argv = shlex.split(command)
    if not argv:
        raise HarnessError("the external agent needs a command: --agent-cmd 'python agent.py'")

    def absolute(word: str, first: bool) -> str:
        if os.path.isabs(word) or (first and os.sep not in word) or not Path(word).exists():
            return word
        return str(Path(word).resolve())

    return [absolute(a, i == 0) for i, a in enumerate(argv)]


@agent("external", config=ExternalConfig, models=("llm",), images=lambda cfg: cfg.images)
def make_external(context: AgentContext) -> IsolatedAgent:
    cfg: ExternalConfig = context.config
    argv = external_argv(cfg.command)
    folder = Path(tempfile.mkdtemp(prefix="vlnnf-agent-external-"))
    cwd = folder / "work"
    cwd.mkdir()
    return IsolatedAgent("external", argv, context,
                         config={"command": cfg.command, "images": cfg.images},
                         folder=folder, cwd=cwd, env=child_env(folder, None))
