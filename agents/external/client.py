"""A reference client of the agent protocol (docs/agent-protocol.md), in plain Python.

It imports nothing of the harness (only the standard library), so it shows what an agent in
any stack has to do to be replayed by ``harness replay --agent-cmd "python client.py"``:

- read one JSON message per line on stdin, write one per line on stdout (flushed);
- answer ``start`` with ``ready``, ``reset`` with ``done``, ``act`` with ``action``;
- while it decides, it may send requests: here one model call (``chat``) per episode, at its
  first step, whose answer arrives as ``reply`` (or ``raise``); and step-log lines (``log``),
  which get no answer.

The agent is a seeded random walk: its randomness comes from sha256 of the run seed and the
episode's content (scan, start, heading, instruction), so a run is reproducible; it stops
with NOT-FOUND after a few moves (or when the budget or the candidates run out).
"""

from __future__ import annotations

import hashlib
import json
import random
import sys
from typing import Any

#: Moves before it gives its decision.
WALK = 4


def plain(v: Any) -> Any:
    """A wire value with its type tags taken off: a dataclass becomes the dict of its fields,
    a tuple or set a list, an enum its value (enough for an agent that reads fields)."""
    if isinstance(v, list):
        return [plain(x) for x in v]
    if not isinstance(v, dict):
        return v
    if "$dc" in v:
        return {k: plain(x) for k, x in v["f"].items()}
    if len(v) == 1:
        (tag, p), = v.items()
        if tag in ("$t", "$ts", "$fs", "$set"):
            return [plain(x) for x in p]
        if tag == "$dcs":  # a tuple of one dataclass, as columns: one dict per item
            _, cols, _, count = p
            return [{k: plain(c[i]) for k, c in cols.items()} for i in range(count)]
        if tag == "$e":
            return plain(p[1])
        if tag in ("$mp",):
            return plain(p)
        if tag == "$d":
            return {json.dumps(plain(k)): plain(x) for k, x in p}
        if tag.startswith("$"):
            return p  # arrays, bytes: left encoded (this agent reads none)
    return {k: plain(x) for k, x in v.items()}


def action(kind: str, viewpoint: str | None = None) -> dict[str, Any]:
    """An ``Action`` as the harness reads it: kind move / found / not_found / give_up."""
    return {"$dc": "harness.runtime.env:Action",
            "f": {"kind": {"$e": ["harness.runtime.env:ActionKind", kind]}, "viewpoint": viewpoint,
                  "obj_id": None}}


def user_message(text: str) -> dict[str, Any]:
    """One user ``Message`` with one text part."""
    part = {"$dc": "cache.llm.types:TextPart", "f": {"text": text}}
    return {"$dc": "cache.llm.types:Message", "f": {"role": "user", "content": {"$t": [part]}}}


class Client:
    def __init__(self, inp: Any = sys.stdin, out: Any = sys.stdout) -> None:
        self.inp = inp
        self.out = out
        self.seed = 0
        self.rng = random.Random(0)
        self.asked = False
        self.instruction = ""

    def send(self, msg: dict[str, Any]) -> None:
        self.out.write(json.dumps(msg, separators=(",", ":")) + "\n")
        if msg.get("op") != "log":  # a log line needs no answer: it goes with the next one
            self.out.flush()

    def receive(self) -> dict[str, Any] | None:
        line = self.inp.readline()
        return json.loads(line) if line else None

    def chat(self, text: str) -> str:
        """One model call through the harness (recorded and cached there)."""
        self.send({"op": "chat", "role": "llm", "messages": {"$t": [user_message(text)]},
                   "options": {"max_tokens": 32}})
        reply = self.receive()
        if reply is None:
            raise SystemExit(0)
        if reply["op"] == "raise":
            raise RuntimeError(f"{reply['error']['type']}: {reply['error']['message']}")
        return str(plain(reply["value"])["text"])

    def log(self, method: str, *args: str) -> None:
        self.send({"op": "log", "method": method, "args": list(args)})

    def reset(self, spec: dict[str, Any]) -> None:
        what = json.dumps([self.seed, spec["scan"], spec["start"], spec["heading"],
                           spec["instruction"]])
        self.rng = random.Random(int.from_bytes(hashlib.sha256(what.encode()).digest()[:8],
                                                "big"))
        self.asked = False
        self.instruction = spec["instruction"]

    def act(self, obs: dict[str, Any]) -> dict[str, Any]:
        if not self.asked:
            self.asked = True
            answer = self.chat(f"Instruction: {self.instruction}\nWhere should I look first?")
            self.log("observation", f"asked the model where to look; it said {answer[:80]!r}")
        candidates = [c["viewpoint"] for c in obs["candidates"]]
        if obs["step"] >= WALK or not candidates or obs["steps_left"] <= 0:
            self.log("parsed", "not_found")
            return action("not_found")
        to = self.rng.choice(candidates)
        self.log("parsed", f"move {to}")
        return action("move", to)

    def serve(self) -> int:
        while True:
            msg = self.receive()
            if msg is None or msg["op"] == "close":
                return 0
            op = msg["op"]
            try:
                if op == "start":
                    self.seed = int(msg["seed"])
                    self.send({"op": "ready"})
                elif op == "reset":
                    self.reset(plain(msg["spec"]))
                    self.send({"op": "done"})
                elif op == "act":
                    self.send({"op": "action", "action": self.act(plain(msg["observation"]))})
                else:
                    raise ValueError(f"unknown message {op!r}")
            except Exception as e:  # noqa: BLE001 - the episode's ERROR record shows it
                self.send({"op": "error", "error": {"module": "", "type": type(e).__name__,
                                                    "message": str(e)}})


if __name__ == "__main__":
    sys.exit(Client().serve())
