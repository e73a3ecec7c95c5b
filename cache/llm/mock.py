"""The deterministic mock LLM (backend ``"mock"``) and a scripted one (backend ``"scripted"``).

Owns ``MockLLM``, which answers the project's own prompts (``cache.llm.prompts``) in their
expected formats by reading the prompt as a model would, without any network or weights:

- Rewriter prompt -> ``{'new_target_object': 'the X', 'new_instruction': ...}`` with X a
  household object unlike every object in ``avoid_objects`` and the target; only the target
  phrase (and, when it does not suit X, its verb) changes. The choice varies with a hash of
  (instruction, seed, sample_index), so episodes and resamples get different answers.
- Landmark prompt -> ``with landmark`` / ``without landmark`` from spatial-relation cues.
- In-Room Explorer prompt (NavGPT format) -> ``Final Answer: Found`` when the latest
  observation lists the target, else a move to the unvisited navigable viewpoint with the most
  free space, else ``Final Answer: Not found!``.
- Scene-summary prompt (NavGPT's observation summariser) -> one sentence built from the
  three captions alone: the middle (level) one, then the top one "above" and the down one
  "below", each left out when it repeats one before it.
- An agent's prompt (NavGPT, MapGPT, Set-of-Marks, ...) -> that agent's reader in
  ``agents/<name>/mock.py`` (``cache.llm.mock_kit``), under the model id's profile
  (``mock-llm-v1``, ``mock-careful``, ``mock-hasty``, ``mock-noisy``).
- Anything else -> a clearly marked, deterministic generic answer.

Token counts are word counts, cost 0, latency 0. ``ScriptedLLM`` returns given answers in order,
for unit tests that need exact control.
"""

from __future__ import annotations

import ast
import hashlib
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from cache.llm.backends import backend
from cache.llm.mock_kit import DEFAULT_PROFILE, MockDraw, mock_sources_hash, reader_for
from cache.llm.mock_kit import profile as mock_profile
from cache.llm.prompts import (
    ACTION_MAKER,
    EXPLORER_BEGIN,
    EXPLORER_MARKER,
    LANDMARK_MARKER,
    REWRITER_MARKER,
    REWRITER_TURN_MARKER,
    SCENE_SUMMARY_MARKER,
    SCENE_VIEWS,
)
from cache.llm.types import LLMRequest, LLMResponse
from cache.perception.vocab import singular

#: Replacement targets with a verb that suits each, as the paper's example pairs
#: 'the mirror' with 'take'. Kept sorted only for readability; order matters for the hash pick.
HOUSEHOLD_OBJECTS: tuple[tuple[str, str], ...] = (
    ("alarm clock", "check"), ("armchair", "sit on"), ("backpack", "pick up"),
    ("basket", "empty"), ("bathrobe", "fold"), ("bench", "sit on"), ("blanket", "fold"),
    ("bookshelf", "dust"), ("bowl", "wash"), ("broom", "grab"), ("bucket", "empty"),
    ("candle", "light"), ("clock", "check"), ("coat rack", "move"), ("cushion", "fluff"),
    ("desk", "clean"), ("dresser", "open"), ("drum", "play"), ("easel", "fold"),
    ("fire extinguisher", "check"), ("fish tank", "clean"), ("flower pot", "water"),
    ("globe", "spin"), ("guitar", "play"), ("hair dryer", "unplug"), ("hamper", "empty"),
    ("hat", "pick up"), ("ironing board", "fold"), ("kettle", "fill"), ("ladder", "fold"),
    ("laptop", "close"), ("laundry basket", "empty"), ("magazine rack", "tidy"),
    ("microwave", "open"), ("mirror", "take"), ("newspaper", "pick up"),
    ("piano", "play"), ("printer", "switch off"), ("radio", "turn off"),
    ("rocking chair", "sit on"), ("safe", "open"), ("scale", "step on"),
    ("sewing machine", "cover"), ("speaker", "turn off"), ("statue", "dust"),
    ("stool", "sit on"), ("suitcase", "open"), ("teapot", "fill"), ("telescope", "adjust"),
    ("tennis racket", "pick up"), ("toolbox", "open"), ("typewriter", "cover"),
    ("umbrella", "close"), ("vacuum cleaner", "unplug"), ("violin", "play"),
    ("water cooler", "refill"), ("wine rack", "dust"), ("yoga mat", "roll up"),
)

#: Words that relate a target to another object: their presence makes a landmark.
SPATIAL_CUES: tuple[str, ...] = (
    "next to", "beside", "besides", "near", "nearest", "nearby", "closest to", "close to",
    "by the", "under", "underneath", "beneath", "below", "above", "over the", "on top of",
    "between", "in front of", "behind", "across from", "opposite", "adjacent to", "left of",
    "right of", "against", "alongside", "facing", "surrounded by", "hanging on", "mounted on",
    "on the wall", "inside the", "in the middle of", "at the end of", "at the foot of",
    "closest", "furthest", "farthest",
)
_CUE_RE = re.compile(r"\b(?:" + "|".join(re.escape(c) for c in SPATIAL_CUES) + r")\b")

# Verbs that fit any object; an instruction using one keeps it.
_GENERIC_VERBS = ("find", "locate", "touch", "go to", "look at", "look for", "check", "bring",
                  "get", "take", "grab", "pick up", "approach", "walk to", "move to", "stand by")
# Verbs REVERIE instructions use before their target (longest first, so "turn on" beats "turn").
_INSTRUCTION_VERBS = tuple(sorted({
    *_GENERIC_VERBS, "turn on", "turn off", "switch on", "switch off", "clean", "wipe",
    "wipe down", "dust", "open", "close", "shut", "fix", "straighten", "water", "empty", "fold",
    "make", "bring me", "move", "remove", "sit on", "sit in", "push", "pull", "wash", "flush",
    "adjust", "lift", "turn", "fluff", "arrange", "spray", "polish", "tighten", "unplug",
    "plug in", "hang", "rotate", "use", "lie on", "lay on", "play", "light", "fill", "refill",
    "empty out", "set", "clear", "organize", "tidy", "feed", "examine", "inspect", "press",
}, key=len, reverse=True))
_DETERMINERS = ("the", "a", "an", "that", "this", "these", "those", "its", "his", "her",
                "their", "your", "my")
_STOPWORDS = frozenset({"the", "a", "an", "of", "for", "and", "on", "in", "to", "with", "at"})


def _words(phrase: str) -> set[str]:
    return {singular(w) for w in re.findall(r"[a-z]+", phrase.lower()) if w not in _STOPWORDS}


def _norm_phrase(phrase: str) -> str:
    words = re.findall(r"[a-z]+", phrase.lower())
    while words and words[0] in _DETERMINERS:
        words = words[1:]
    return " ".join(singular(w) for w in words)


def _hash_int(*parts: object) -> int:
    text = "\x1f".join(str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "big")


def _truncate_words(text: str, max_words: int) -> str:
    """The text cut after its first ``max_words`` words, whitespace kept (max_tokens)."""
    spans = list(re.finditer(r"\S+", text))
    return text if len(spans) <= max_words else text[:spans[max_words - 1].end()]


def _truncate_at_stop(text: str, stop: Sequence[str]) -> str:
    cuts = [text.find(s) for s in stop if s and s in text]
    return text[:min(cuts)] if cuts else text


# --------------------------------------------------------------------------------- rewriter


@dataclass(frozen=True)
class _RewriterInputs:
    instruction: str
    target_object: str
    avoid_objects: tuple[str, ...]


def _read_rewriter_inputs(prompt: str) -> _RewriterInputs | None:
    turn = prompt.rsplit(REWRITER_TURN_MARKER, 1)[-1]
    start, end = turn.find("{"), turn.rfind("}")
    if start == -1 or end <= start:
        return None
    try:
        obj = ast.literal_eval(turn[start:end + 1])
    except (ValueError, SyntaxError):
        return None
    if not isinstance(obj, dict):
        return None
    instruction, target = obj.get("instruction"), obj.get("target_object")
    avoid = obj.get("avoid_objects") or []
    if not isinstance(instruction, str) or not isinstance(target, str) \
            or not isinstance(avoid, list | tuple):
        return None
    return _RewriterInputs(instruction, target, tuple(str(a) for a in avoid))


def allowed_replacements(target_object: str, avoid_objects: Sequence[str]
                         ) -> list[tuple[str, str]]:
    """Household objects unlike the target and every avoided object: none shares a word with
    them (so avoiding ``fan`` also rules out ``exhaust fan``)."""
    banned: set[str] = set()
    for phrase in (target_object, *avoid_objects):
        banned |= _words(phrase)
    return [(obj, verb) for obj, verb in HOUSEHOLD_OBJECTS if not (_words(obj) & banned)]


def _rewrite_instruction(instruction: str, target: str, new_object: str, new_verb: str) -> str:
    """Replace the target phrase (and an object-specific verb right before it)."""
    det = "|".join(_DETERMINERS)
    for phrase in (target.strip(), target.strip().split()[-1] if target.strip() else ""):
        if not phrase:
            continue
        words = [re.escape(w) for w in phrase.split()]
        head = r"\s+".join(words) + r"(?:e?s)?"
        m = re.search(rf"\b(?:(?:{det})\s+)?{head}\b", instruction, flags=re.IGNORECASE)
        if m is None:
            continue
        before, after = instruction[:m.start()], instruction[m.end():]
        if not re.match(rf"(?:{det})\s", m.group(0), flags=re.IGNORECASE):
            # A head-word match ("ball" of "the big ball"): its modifiers go with it, or the
            # answer would read "the big the typewriter".
            mods = re.search(rf"\b(?:{det})\s+(?:[\w'-]+\s+){{1,3}}$", before,
                             flags=re.IGNORECASE)
            if mods:
                before = before[:mods.start()]
        verb = re.search(r"\b(" + "|".join(re.escape(v) for v in _INSTRUCTION_VERBS)
                         + r")\s+$", before, flags=re.IGNORECASE)
        if verb and verb.group(1).lower() not in _GENERIC_VERBS:
            before = before[:verb.start()] + new_verb + " "
        return f"{before}the {new_object}{after}"
    # The target is not written in the instruction: keep it whole and add the new object.
    return f"{instruction.rstrip(' .')} and {new_verb} the {new_object}"


def answer_rewriter(prompt: str, seed: int | None, sample_index: int) -> str:
    """The mock's answer to a Rewriter prompt."""
    inputs = _read_rewriter_inputs(prompt)
    if inputs is None:
        return "I could not read the inputs of this request."
    options = allowed_replacements(inputs.target_object, inputs.avoid_objects)
    if not options:
        return "Every object I know is in the avoid_objects list; I cannot choose one."
    new_object, new_verb = options[_hash_int(inputs.instruction, seed, sample_index)
                                   % len(options)]
    new_instruction = _rewrite_instruction(inputs.instruction, inputs.target_object,
                                           new_object, new_verb)
    return ("{\n"
            f"    'new_target_object': {'the ' + new_object!r},\n"
            f"    'new_instruction': {new_instruction!r},\n"
            "}")


# --------------------------------------------------------------------------------- landmark


def has_spatial_cue(text: str) -> bool:
    """Whether a text relates something to another object (one of ``SPATIAL_CUES``)."""
    return _CUE_RE.search(" ".join(text.lower().split())) is not None


def answer_landmark(prompt: str) -> str:
    """The mock's answer to the landmark-classifier prompt."""
    lines = re.findall(r"^Instruction:\s*(.*)$", prompt, flags=re.MULTILINE)
    instruction = lines[-1] if lines else prompt
    return "with landmark" if has_spatial_cue(instruction) else "without landmark"


# ---------------------------------------------------------------------------- scene summary


def answer_scene_summary(prompt: str) -> str:
    """The mock's answer to a scene-summary prompt: a function of its three captions."""
    body = prompt.split(SCENE_SUMMARY_MARKER, 1)[-1]
    caps = {}
    for name in SCENE_VIEWS:
        m = re.search(rf"^{name}: (.*)$", body, flags=re.MULTILINE)
        caps[name] = m.group(1).strip().rstrip(".").strip() if m else ""
    top, down, middle = (caps[n] for n in SCENE_VIEWS)
    seen: list[str] = []
    parts: list[tuple[str, str]] = []
    for text, where in ((middle, ""), (top, "above"), (down, "below")):
        if text and text.lower() not in seen:
            seen.append(text.lower())
            parts.append((text, where))
    if not parts:
        return "A scene with nothing described."
    head, *rest = parts
    sentence = head[0][:1].upper() + head[0][1:]
    if rest:
        sentence += ", with " + " and ".join(f"{t} {w}" for t, w in rest)
    return sentence + "."


# --------------------------------------------------------------------------------- explorer


@dataclass(frozen=True)
class _Observation:
    viewpoint: str | None
    objects: tuple[str, ...]
    navigable: tuple[tuple[str, float | None], ...]  # (viewpoint id, free space in m)


_OBS_SPLIT = re.compile(r"(?:^|\n)(?:Initial Observation|Observation)\s*:", re.IGNORECASE)
_NEXT_LABEL = re.compile(r"\n\s*(?:Thought|Action|Final Answer)\s*:", re.IGNORECASE)


def _read_observation(segment: str) -> _Observation:
    cur = re.search(r"Current Viewpoint\s*[\"']([^\"']+)[\"']", segment, flags=re.IGNORECASE)
    objects: list[str] = []
    for line in re.findall(r"^\s*Objects?\b[^:\n]*:\s*(.*)$", segment,
                           flags=re.MULTILINE | re.IGNORECASE):
        for item in line.split(","):
            item = re.sub(r"\(.*?\)", "", item).strip().strip(".")
            if item and item.lower() != "none":
                objects.append(item)
    navigable: list[tuple[str, float | None]] = []
    header = re.search(r"Navigable Viewpoints?\s*:", segment, flags=re.IGNORECASE)
    if header:
        for vid, rest in re.findall(r"^\s*[\"']([^\"']+)[\"']\s*:\s*(.*)$",
                                    segment[header.end():], flags=re.MULTILINE):
            free = re.search(r"free[\s_-]*space[^0-9\n]*([0-9]+(?:\.[0-9]+)?)", rest,
                             flags=re.IGNORECASE)
            navigable.append((vid, float(free.group(1)) if free else None))
    return _Observation(cur.group(1) if cur else None, tuple(objects), tuple(navigable))


def instruction_targets(instruction: str, objects: Sequence[str]) -> list[str]:
    """Objects of a list that an instruction names as its target, not as a landmark.

    An occurrence counts as a landmark when a spatial cue stands among the four words before it
    in the same clause ("the mirror nearest the bedroom door": ``door`` is a landmark).
    """
    text = " ".join(instruction.lower().split())
    hits: list[str] = []
    for obj in objects:
        norm = _norm_phrase(obj)
        if not norm:
            continue
        words = [re.escape(w) for w in norm.split()]
        pattern = r"\b" + r"\s+".join(words) + r"(?:e?s)?\b"
        for m in re.finditer(pattern, text):
            clause = re.split(r"[,;.]|\band\b|\bthen\b", text[:m.start()])[-1]
            window = " ".join(clause.split()[-4:])
            if not _CUE_RE.search(window):
                hits.append(obj)
                break
    return hits


def _explicit_target(episode: str) -> str | None:
    m = re.search(r"Target object\s*:\s*[\"']?([^\"'\n]+)", episode, flags=re.IGNORECASE)
    return m.group(1).strip() if m else None


def answer_explorer(prompt: str) -> str:
    """The mock's answer to an In-Room Explorer prompt."""
    episode = prompt.rsplit(EXPLORER_BEGIN, 1)[-1]
    instr = re.search(r"^Instruction:\s*(.*)$", episode, flags=re.MULTILINE)
    instruction = instr.group(1) if instr else ""
    segments = []
    for seg in _OBS_SPLIT.split(episode)[1:]:
        nxt = _NEXT_LABEL.search(seg)
        segments.append(seg[:nxt.start()] if nxt else seg)
    observations = [_read_observation(s) for s in segments]
    latest = observations[-1] if observations else _Observation(None, (), ())
    visited = {o.viewpoint for o in observations if o.viewpoint}
    visited |= {m.strip() for m in re.findall(r"Action\s+Input\s*:\s*[\"']?([^\"'\n]+)",
                                              episode, flags=re.IGNORECASE)}

    target = _explicit_target(episode)
    if target is not None:
        seen = [o for o in latest.objects if _norm_phrase(o) == _norm_phrase(target)]
    else:
        seen = instruction_targets(instruction, latest.objects)
    where = f'viewpoint "{latest.viewpoint}"' if latest.viewpoint else "this viewpoint"
    if seen:
        thought = f"I can see the {seen[0]} from {where}, which is the target object."
        body = f"{thought}\nFinal Answer: Found"
    else:
        unvisited = [(vid, free) for vid, free in latest.navigable if vid not in visited]
        if not unvisited:
            thought = ("The target object is not in view and every navigable viewpoint has "
                       "been visited, so the target room is fully explored.")
            body = f"{thought}\nFinal Answer: Not found!"
        else:
            with_free = [(vid, free) for vid, free in unvisited if free is not None]
            if with_free:
                # max() keeps the first of equal distances: ties go to the listed order.
                vid, free = max(with_free, key=lambda vf: vf[1] or 0.0)
                why = f"has the most free space ({free:.2f} m) to explore"
            else:
                vid, why = unvisited[0][0], "is the first unvisited viewpoint"
            thought = (f"The target object is not in view from {where}. Viewpoint \"{vid}\" is "
                       f"unvisited and {why}.")
            body = f'{thought}\nAction: {ACTION_MAKER}\nAction Input: "{vid}"'
    # The prompt ends inside an open "Thought:" (the template's last line, or the scratchpad's
    # fresh "Thought:"); a model continues it rather than writing the label again.
    tail = episode.rsplit("Thought:", 1)[-1] if "Thought:" in episode else "\n"
    open_thought = "Thought:" in episode and not re.search(
        r"(?:Action|Observation|Final Answer)\s*:", tail, flags=re.IGNORECASE)
    if not open_thought:
        return f"Thought: {body}"
    if tail.rstrip().endswith(","):  # continuing "... according to the instruction, "
        body = body[0].lower() + body[1:]
    return body if prompt[-1:].isspace() else " " + body


# ------------------------------------------------------------------------------------ mock


def generic_answer(prompt: str) -> str:
    """The answer to a prompt the mock does not recognise: marked, and stable per prompt."""
    digest = hashlib.sha256(prompt.encode("utf-8")).hexdigest()[:12]
    return f"[mock-llm] unrecognised prompt {digest}: no answer format known."


@backend("mock")
class MockLLM:
    """The deterministic mock LLM (see the module docstring)."""

    name = "mock"

    def __init__(self, model: str = DEFAULT_PROFILE) -> None:
        self.profile = mock_profile(model)  # an unknown model id is an error, not a default
        self.model = model
        # The mock's "weights" are its sources: editing a prompt reader changes its answers,
        # so the endpoint (part of every cache key) names their hash and old answers no
        # longer replay as if they were the new mock's.
        self.endpoint = f"mock-sources-{mock_sources_hash()}"

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model}

    def answer(self, prompt: str, seed: int | None = 0, sample_index: int = 0) -> str:
        """The raw answer to a prompt text (before stop sequences and max_tokens)."""
        entry = reader_for(prompt)
        if entry is not None:
            return entry.reader(prompt, self.profile, MockDraw(prompt, seed, sample_index))
        if EXPLORER_MARKER in prompt and EXPLORER_BEGIN in prompt:
            return answer_explorer(prompt)
        if REWRITER_MARKER in prompt:
            return answer_rewriter(prompt, seed, sample_index)
        if LANDMARK_MARKER in prompt:
            return answer_landmark(prompt)
        if SCENE_SUMMARY_MARKER in prompt:
            return answer_scene_summary(prompt)
        return generic_answer(prompt)

    def complete(self, request: LLMRequest) -> LLMResponse:
        if request.backend != self.name or request.model != self.model:
            raise ValueError(f"request is for {request.backend}/{request.model}, "
                             f"backend is {self.name}/{self.model}")
        prompt = request.prompt_text
        text = self.answer(prompt, request.seed, request.sample_index)
        if request.choices:
            # Choice mode (stop and max_tokens play no part, as for a scoring model): the
            # normal answer if it is a choice, else the first choice that starts it, else the
            # first choice.
            if text not in request.choices:
                text = next((c for c in request.choices if text.startswith(c)),
                            request.choices[0])
        else:
            text = _truncate_words(_truncate_at_stop(text, request.stop), request.max_tokens)
        return LLMResponse(text=text, prompt_tokens=len(prompt.split()),
                           completion_tokens=len(text.split()), latency_s=0.0,
                           created=time.time(), cost_usd=0.0, cache="off")


@backend("scripted")
class ScriptedLLM:
    """Returns ``answers`` in order, one per call (then raises); for exact unit tests.

    Stateful by design, so use it with the cache ``off``: two identical requests get different
    answers, which a cache would hide.
    """

    name = "scripted"

    def __init__(self, answers: Sequence[str], model: str = "scripted") -> None:
        self.model = model
        self.answers = tuple(answers)
        self.calls: list[LLMRequest] = []

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "model": self.model, "answers": list(self.answers)}

    def complete(self, request: LLMRequest) -> LLMResponse:
        if len(self.calls) >= len(self.answers):
            raise IndexError(f"scripted LLM has only {len(self.answers)} answers")
        text = self.answers[len(self.calls)]
        if request.choices and text not in request.choices:
            raise ValueError(f"scripted answer {text!r} is not one of the request's choices "
                             f"{list(request.choices)}")
        self.calls.append(request)
        return LLMResponse(text=text, prompt_tokens=len(request.prompt_text.split()),
                           completion_tokens=len(text.split()), latency_s=0.0,
                           created=time.time(), cost_usd=0.0, cache="off")
