"""VLN-NF dataset construction (paper, Sec. 3.2): filter, classify, reference, rewrite and verify.

For every instruction of a REVERIE split this module decides, step by step, whether it yields a
FOUND/NF pair or is dropped, and why. Steps, in order, each a drop rule when it fails:

(i) well-defined target room and object (per REVERIE episode, then per instruction)
    ``no_target_room``            the goal viewpoint (last of the REVERIE path) has no room label;
    ``target_room_no_viewpoints`` the target room has no viewpoint in the navigation graph;
    ``empty_avoid_list``          no object is visible from any viewpoint of the target room, so
                                  there is no avoid list (and no coverage to measure);
    ``target_not_visible_in_room`` the REVERIE object is not visible from any viewpoint of the
                                  target room;
    ``target_not_in_instruction`` the instruction writes neither the object's name nor its head
                                  word (``target.find_target``).
landmark classification (the LLM; decides the reference protocol)
    ``landmark_unparseable``      no parseable answer after ``1 + max_retries`` samples.
(iii) reference exploration (``harness.references.paths``, Alg. 1-3)
    ``reference_unavailable``     the reference paths cannot be built (e.g. more than 15
                                  localized candidates);
    ``coverage_below_min``        reference coverage below ``min_coverage`` (0.85).
(ii) rewrite-and-verify, ``1 + max_retries`` attempts; a drop is named after the cause of the
    last rejected attempt:
    ``rewriter_unparseable``      the answer has no new target and instruction;
    ``rewriter_refused``          the model refused;
    ``rewriter_chose_avoided_object`` the new target is of a kind on the avoid list;
    ``rewrite_changed_more_than_target`` the rewrite changed more than the target phrase and
                                  its verb (``target.check_rewrite``);
    ``verifier_detected_target``  the verifier saw the new target in the room (never verified).

A target the verifier detects is blacklisted: added to the avoid list of every later attempt.
Within an attempt the cheap checks run first (parse, avoid list, ``check_rewrite``), the
verifier last. References are built before the rewriter is asked, so no LLM call is spent on
an episode the coverage filter drops. Every attempt is recorded with its cause.

Rewrite-and-verify runs in rounds over all instructions of a split: round ``i`` asks attempt
``i`` of every instruction still open, then verifies that round's candidates together (one
perception precompute per round for labels not yet cached). An instruction's attempts depend
only on its own answers, so the result equals a one-by-one run; entries and drops are written
in REVERIE file order.

The temperature is 0 for attempt 0 and ``resample_temperature`` for resamples; the request
seed is ``seed`` and the ``sample_index`` the attempt number, so every answer is a cache entry
of its own and a replay-only rerun reproduces the build exactly.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from cache.llm.cache import CachedLLM
from cache.llm.errors import LLMCallError, LLMRefusalError
from cache.llm.prompts import (
    LANDMARK,
    REWRITER,
    ParseError,
    build_landmark_prompt,
    build_rewriter_prompt,
    parse_landmark_answer,
    parse_rewriter_answer,
)
from cache.llm.types import Message, Usage
from harness.core.canonical import canonical_json
from harness.core.errors import HarnessError
from harness.dataset.target import (
    TargetSpan,
    avoid_conflict,
    check_rewrite,
    find_target,
    normalize_candidate,
    object_phrase,
)
from harness.dataset.verify import DEFAULT_THRESHOLD, Verifier, verify_absent
from harness.references.paths import DEFAULT_COVERAGE_THRESHOLD, Reference, compute_reference
from harness.world.types import Protocol as RefProtocol
from harness.world.types import ReverieEpisode, Room, Scan

__all__ = [
    "DATASET_FORMAT",
    "DROP_RULES",
    "FILTER_OF_RULE",
    "REJECTION_CAUSES",
    "Attempt",
    "BuildConfig",
    "BuildError",
    "DatasetEntry",
    "Drop",
    "SplitResult",
    "WorldLike",
    "build_split",
]

#: Version of the dataset entry layout (``VLNNF_<split>.json``); bump when it changes.
DATASET_FORMAT = 1

#: Every drop rule, in the order the steps run (see the module docstring).
DROP_RULES: tuple[str, ...] = (
    "no_target_room", "target_room_no_viewpoints", "empty_avoid_list",
    "target_not_visible_in_room", "target_not_in_instruction", "landmark_unparseable",
    "reference_unavailable", "coverage_below_min", "rewriter_unparseable", "rewriter_refused",
    "rewriter_chose_avoided_object", "rewrite_changed_more_than_target",
    "verifier_detected_target",
)

#: The paper's filters (Sec. 3, "Dataset statistics and pairing") each rule belongs to.
FILTER_OF_RULE: dict[str, str] = {
    "no_target_room": "i_target_room_object", "target_room_no_viewpoints": "i_target_room_object",
    "empty_avoid_list": "i_target_room_object",
    "target_not_visible_in_room": "i_target_room_object",
    "target_not_in_instruction": "i_target_room_object",
    "landmark_unparseable": "landmark_classification",
    "reference_unavailable": "iii_reference_coverage",
    "coverage_below_min": "iii_reference_coverage",
    "rewriter_unparseable": "ii_rewrite_verify", "rewriter_refused": "ii_rewrite_verify",
    "rewriter_chose_avoided_object": "ii_rewrite_verify",
    "rewrite_changed_more_than_target": "ii_rewrite_verify",
    "verifier_detected_target": "ii_rewrite_verify",
}

#: Causes of a rejected rewriter attempt (``Attempt.cause``), and the drop rule each leads to
#: when it is the last attempt's. The ``rewrite_*`` causes are ``target.check_rewrite``'s.
REJECTION_CAUSES: dict[str, str] = {
    "unparseable": "rewriter_unparseable",
    "refused": "rewriter_refused",
    "avoided_object": "rewriter_chose_avoided_object",
    "rewrite_unchanged": "rewrite_changed_more_than_target",
    "rewrite_outside_target": "rewrite_changed_more_than_target",
    "rewrite_kept_target": "rewrite_changed_more_than_target",
    "rewrite_new_target_missing": "rewrite_changed_more_than_target",
    "rewrite_too_long": "rewrite_changed_more_than_target",
    "rewrite_left_old_modifiers": "rewrite_changed_more_than_target",
    "verifier_detected": "verifier_detected_target",
}


class BuildError(HarnessError):
    """The build cannot go on (an LLM backend failure); names the instruction. Nothing is
    written when it is raised."""


class WorldLike(Protocol):
    """What the builder reads of a world (``harness.world.World`` is one)."""

    def reverie_episodes(self, split: str) -> list[ReverieEpisode]: ...

    def scan(self, scan_id: str) -> Scan: ...


@dataclass(frozen=True)
class BuildConfig:
    """Settings of one build; every field is written into the manifest.

    threshold: verifier rejection threshold; a view with confidence >= it rejects (0.7).
    max_retries: resamples after the first attempt, for the rewriter and the landmark
        classifier alike (so at most ``1 + max_retries`` calls each).
    min_coverage: minimum reference coverage (Alg. 3 filter, 0.85).
    seed: sampling seed of every LLM request, and the audit sample's seed.
    max_verb_words: words before the target phrase a rewrite may change (its verb).
    audit_fraction: share of pairs exported for the human audit (5%).
    resample_temperature: temperature of resamples (attempt 0 is greedy, temperature 0), so a
        real model can answer a repeated request differently.
    rewriter_max_tokens / landmark_max_tokens: answer budgets.
    """

    threshold: float = DEFAULT_THRESHOLD
    max_retries: int = 5
    min_coverage: float = DEFAULT_COVERAGE_THRESHOLD
    seed: int = 0
    max_verb_words: int = 3
    audit_fraction: float = 0.05
    resample_temperature: float = 0.7
    rewriter_max_tokens: int = 256
    landmark_max_tokens: int = 16

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"verifier threshold {self.threshold} is outside [0, 1]")
        if not 0.0 <= self.min_coverage <= 1.0:
            raise ValueError(f"min coverage {self.min_coverage} is outside [0, 1]")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if not 0.0 < self.audit_fraction <= 1.0:
            raise ValueError(f"audit_fraction must be in (0, 1], got {self.audit_fraction}")

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Attempt:
    """One rewriter attempt.

    sample_index: the request's sample index (0 = first attempt).
    cause: ``"accepted"`` or a key of ``REJECTION_CAUSES``.
    candidate: the proposed new target as answered (``None`` when unparseable).
    instruction: the proposed new instruction (``None`` when unparseable).
    score: the verifier's max confidence (``None`` when the verifier did not run).
    detail: free text (the avoid-list entry hit, the parse error).
    key: the LLM cache key of the request.
    """

    sample_index: int
    cause: str
    candidate: str | None = None
    instruction: str | None = None
    score: float | None = None
    detail: str = ""
    key: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"sample_index": self.sample_index, "cause": self.cause,
                "candidate": self.candidate, "instruction": self.instruction,
                "score": self.score, "detail": self.detail, "key": self.key}


@dataclass(frozen=True)
class Drop:
    """One dropped REVERIE instruction: which rule, why, and the rewriter attempts made."""

    instr_id: str
    reverie_id: str
    scan: str
    rule: str
    detail: str
    attempts: tuple[Attempt, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"instr_id": self.instr_id, "reverie_id": self.reverie_id, "scan": self.scan,
                "rule": self.rule, "filter": FILTER_OF_RULE[self.rule], "detail": self.detail,
                "attempts": [a.to_dict() for a in self.attempts]}


@dataclass(frozen=True)
class DatasetEntry:
    """One episode of the VLN-NF dataset file, field by field (``VLNNF_<split>.json``).

    Fields read by ``harness.world.world.load_dataset``: instr_id, pair_id, reverie_id, scan,
    start, heading, instruction, target, obj_id, label, path, protocol, has_landmark,
    provenance. The others record the reference and the room for users and audits.

    instr_id: ``f"{reverie id}_{k}"`` (FOUND) or that plus ``"_nf"`` (NF).
    pair_id: the FOUND instr_id, shared by both episodes of a pair.
    target: the object phrase the instruction names (as written for FOUND, the rewriter's new
        target without its determiner for NF).
    obj_id / obj_name: the ORIGINAL REVERIE object (both episodes): id and BBox name.
    label: ``"FOUND"`` or ``"NOT_FOUND"``.
    path: REVERIE's ground-truth path, start to goal.
    target_room: room id (``harness.world.types.Room.id``) of the goal viewpoint.
    reach_path / reach_length: Alg. 1 prefix and its length (m).
    explore_path / explore_length: reference exploration walk and its length (m).
    reference_coverage: the walk's object coverage.
    protocol: ``"localized"`` (landmark) or ``"coverage"``.
    has_landmark: the landmark classifier's answer for the original instruction.
    provenance: builder, LLM backend/model, prompt versions, verifier, seed, cache keys.
    """

    instr_id: str
    pair_id: str
    reverie_id: str
    split: str
    scan: str
    start: str
    heading: float
    instruction: str
    target: str
    obj_id: str
    obj_name: str
    label: str
    path: tuple[str, ...]
    target_room: str
    reach_path: tuple[str, ...]
    reach_length: float
    explore_path: tuple[str, ...]
    explore_length: float
    reference_coverage: float
    protocol: str
    has_landmark: bool
    provenance: dict[str, Any] = field(hash=False)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            out[name] = list(v) if isinstance(v, tuple) else v
        return out


@dataclass(frozen=True)
class SplitResult:
    """Everything one split's build produced.

    entries: the dataset, FOUND then NF for each pair, in REVERIE file order.
    drops: one per dropped instruction.
    rejections: rejected rewriter attempts by cause (kept pairs and drops alike).
    counts: instructions, episodes and LLM/verifier call counts.
    source: (instruction, target object phrase) of every REVERIE instruction of the split, the
        reference corpus of the distribution-shift table ("" when the object is unknown).
    audit_context: pair_id -> room viewpoints, avoid list and verifier score, for the audit.
    usage: LLM calls, tokens and cost of the split (cache hits included).
    """

    split: str
    entries: tuple[DatasetEntry, ...]
    drops: tuple[Drop, ...]
    rejections: dict[str, int]
    counts: dict[str, int]
    source: tuple[tuple[str, str], ...]
    audit_context: dict[str, dict[str, Any]]
    usage: Usage = field(default_factory=Usage, compare=False)

    @property
    def pairs(self) -> int:
        return sum(1 for e in self.entries if e.label == "NOT_FOUND")

    def report(self) -> dict[str, Any]:
        """The filtering report of this split: drops per rule and per paper filter."""
        by_rule = Counter(d.rule for d in self.drops)
        by_filter: Counter[str] = Counter()
        for rule, n in by_rule.items():
            by_filter[FILTER_OF_RULE[rule]] += n
        kept = self.pairs
        return {
            "split": self.split,
            "reverie_episodes": self.counts["episodes"],
            "reverie_instructions": self.counts["instructions"],
            "kept_pairs": kept,
            "dropped_instructions": len(self.drops),
            "retained_fraction": (kept / self.counts["instructions"]
                                  if self.counts["instructions"] else 0.0),
            "dropped": {rule: by_rule.get(rule, 0) for rule in DROP_RULES},
            "dropped_by_filter": {f: by_filter.get(f, 0) for f in
                                  ("i_target_room_object", "landmark_classification",
                                   "iii_reference_coverage", "ii_rewrite_verify")},
            "rejected_attempts": {c: self.rejections.get(c, 0) for c in REJECTION_CAUSES},
            "calls": {k: v for k, v in self.counts.items() if k.endswith("_calls")},
            "attempts_of_kept_pairs": dict(sorted(
                Counter(str(c["attempts"]) for c in self.audit_context.values()).items(),
                key=lambda kv: int(kv[0]))),
        }


# ----------------------------------------------------------------------------- the steps


@dataclass(frozen=True)
class _EpisodeContext:
    room: Room
    room_vps: tuple[str, ...]
    avoid: tuple[str, ...]
    obj_name: str


def _episode_context(scan: Scan, ep: ReverieEpisode) -> _EpisodeContext | tuple[str, str]:
    goal = ep.path[-1]
    if goal not in scan.room_of:
        return "no_target_room", f"goal viewpoint {goal} has no room label"
    room = scan.rooms.get(scan.room_of[goal])
    if room is None:
        return "no_target_room", f"room {scan.room_of[goal]} of goal viewpoint {goal} is unknown"
    vps = tuple(sorted(v for v in room.viewpoints if v in scan.graph))
    if not vps:
        return "target_room_no_viewpoints", f"room {room.id} has no viewpoint in the graph"
    names = {object_phrase(s.name) for vp in vps for s in scan.sightings.get(vp, {}).values()}
    names.discard("")
    if not names:
        return "empty_avoid_list", f"no object is visible from room {room.id}"
    sighting = next((scan.sightings[vp][ep.obj_id] for vp in vps
                     if ep.obj_id in scan.sightings.get(vp, {})), None)
    if sighting is None:
        return ("target_not_visible_in_room",
                f"object {ep.obj_id} is not visible from any viewpoint of room {room.id}")
    return _EpisodeContext(room=room, room_vps=vps, avoid=tuple(sorted(names)),
                           obj_name=sighting.name)


def _llm_call(llm: CachedLLM, prompt: str, *, version: str, index: int, cfg: BuildConfig,
              max_tokens: int, instr_id: str, usage: Usage) -> tuple[str | None, str]:
    """(answer text, cache key); text ``None`` when the model refused."""
    temperature = 0.0 if index == 0 else cfg.resample_temperature
    try:
        res = llm.chat([Message.user(prompt)], temperature=temperature, max_tokens=max_tokens,
                       seed=cfg.seed, prompt_version=version, sample_index=index)
    except LLMCallError as exc:
        usage.add(exc.event)
        if isinstance(exc.__cause__, LLMRefusalError):
            return None, exc.event.key
        raise BuildError(f"instruction {instr_id}: {exc}") from exc
    usage.add(res.event)
    return res.response.text, res.event.key


@dataclass
class _Job:
    """One instruction that reached rewrite-and-verify (mutable while its rounds run)."""

    order: int
    ep: ReverieEpisode
    ctx: _EpisodeContext
    text: str
    span: TargetSpan
    instr_id: str
    has_landmark: bool
    landmark_key: str
    ref: Reference
    attempts: list[Attempt] = field(default_factory=list)
    blacklist: list[str] = field(default_factory=list)
    proposal: Attempt | None = None  # passed every check but the verifier, this round

    @property
    def accepted(self) -> bool:
        return bool(self.attempts) and self.attempts[-1].cause == "accepted"


class _Builder:
    def __init__(self, world: WorldLike, split: str, llm: CachedLLM, verifier: Verifier,
                 cfg: BuildConfig) -> None:
        self.world, self.split, self.llm, self.verifier, self.cfg = world, split, llm, verifier, cfg
        self.rejections: Counter[str] = Counter()
        self.usage = Usage()
        self.calls: Counter[str] = Counter()
        self.entries: list[tuple[int, DatasetEntry]] = []
        self.drops: list[tuple[int, Drop]] = []
        self.audit: dict[str, dict[str, Any]] = {}
        self._scores: dict[tuple[str, tuple[str, ...], str], float] = {}
        self.base_provenance = {
            "builder": "harness.dataset", "format_version": DATASET_FORMAT, "seed": cfg.seed,
            "llm": {"backend": llm.name, "model": llm.model},
            "prompts": {"landmark": LANDMARK.version, "rewriter": REWRITER.version},
            "verifier": {**verifier.describe(), "threshold": cfg.threshold},
        }

    # -- steps ----------------------------------------------------------------------------
    def landmark(self, text: str, instr_id: str) -> tuple[bool | None, str, str]:
        """(has_landmark or None, cache key of the answer used, last error)."""
        prompt = build_landmark_prompt(text)
        error = ""
        for i in range(self.cfg.max_retries + 1):
            self.calls["landmark_calls"] += 1
            answer, key = _llm_call(self.llm, prompt, version=LANDMARK.version, index=i,
                                    cfg=self.cfg, max_tokens=self.cfg.landmark_max_tokens,
                                    instr_id=instr_id, usage=self.usage)
            if answer is None:
                error = "model refused"
                continue
            try:
                return parse_landmark_answer(answer) == "with landmark", key, ""
            except ParseError as exc:
                error = str(exc)
        return None, "", error

    def propose(self, job: _Job, i: int) -> None:
        """Attempt ``i`` up to the verifier: a rejection is recorded, a survivor is left in
        ``job.proposal`` for this round's verification."""
        avoid = [*job.ctx.avoid, *job.blacklist]
        prompt = build_rewriter_prompt(job.text, job.span.phrase, avoid)
        self.calls["rewriter_calls"] += 1
        answer, key = _llm_call(self.llm, prompt, version=REWRITER.version, index=i,
                                cfg=self.cfg, max_tokens=self.cfg.rewriter_max_tokens,
                                instr_id=job.instr_id, usage=self.usage)
        if answer is None:
            job.attempts.append(Attempt(i, "refused", key=key))
            return
        try:
            candidate, new_text = parse_rewriter_answer(answer)
        except ParseError as exc:
            job.attempts.append(Attempt(i, "unparseable", detail=str(exc), key=key))
            return
        hit = avoid_conflict(candidate, avoid)
        if hit is not None:
            job.attempts.append(Attempt(i, "avoided_object", candidate, new_text,
                                        detail=f"same kind as avoid-list entry {hit!r}",
                                        key=key))
            return
        reason = check_rewrite(job.text, new_text, job.span, candidate, self.cfg.max_verb_words)
        if reason is not None:
            job.attempts.append(Attempt(i, reason, candidate, new_text, key=key))
            return
        job.proposal = Attempt(i, "accepted", candidate, new_text, key=key)

    def score(self, scan: str, vps: tuple[str, ...], label: str) -> float:
        k = (scan, vps, label)
        if k not in self._scores:
            self.calls["verifier_calls"] += 1
            self._scores[k] = verify_absent(self.verifier, scan, vps, label,
                                            self.cfg.threshold).max_score
        return self._scores[k]

    def verify(self, job: _Job) -> None:
        p = job.proposal
        assert p is not None and p.candidate is not None
        job.proposal = None
        label = normalize_candidate(p.candidate)
        score = self.score(job.ep.scan, job.ctx.room_vps, label)
        if score >= self.cfg.threshold:
            job.blacklist.append(label)
            job.attempts.append(Attempt(p.sample_index, "verifier_detected", p.candidate,
                                        p.instruction, score,
                                        detail=f"max confidence {score:.4f} >= "
                                               f"{self.cfg.threshold}", key=p.key))
        else:
            job.attempts.append(Attempt(p.sample_index, "accepted", p.candidate, p.instruction,
                                        score, key=p.key))

    def rewrite_and_verify(self, jobs: Sequence[_Job]) -> None:
        """Round ``i`` asks every unfinished job's attempt ``i``, then verifies the survivors
        together, so a perception-backed verifier detects each round's new labels in one
        batch (``Verifier.prepare``). Each job's attempts depend only on its own answers."""
        pending = list(jobs)
        for i in range(self.cfg.max_retries + 1):
            if not pending:
                break
            for job in pending:
                self.propose(job, i)
            proposed = [j for j in pending if j.proposal is not None]
            queries = sorted({(j.ep.scan, j.ctx.room_vps,
                               normalize_candidate(j.proposal.candidate or ""))
                              for j in proposed if j.proposal is not None} - set(self._scores))
            prepare = getattr(self.verifier, "prepare", None)
            if queries and callable(prepare):
                prepare(queries)
            for job in proposed:
                self.verify(job)
            pending = [j for j in pending if not j.accepted]
        for job in jobs:
            for a in job.attempts:
                if a.cause != "accepted":
                    self.rejections[a.cause] += 1

    # -- one instruction ------------------------------------------------------------------
    def drop(self, order: int, instr_id: str, ep: ReverieEpisode, rule: str, detail: str,
             attempts: Sequence[Attempt] = ()) -> None:
        self.drops.append((order, Drop(instr_id, ep.id, ep.scan, rule, detail,
                                       tuple(attempts))))

    def prepare_instruction(self, order: int, scan: Scan, ep: ReverieEpisode,
                            ctx: _EpisodeContext, k: int, text: str,
                            refs: dict[str, Reference | str]) -> _Job | None:
        """Steps before the rewriter; a job for rewrite-and-verify, or None (dropped)."""
        instr_id = f"{ep.id}_{k}"
        span = find_target(text, ctx.obj_name)
        if span is None:
            self.drop(order, instr_id, ep, "target_not_in_instruction",
                      f"neither {object_phrase(ctx.obj_name)!r} nor its head word occurs")
            return None
        has_lm, lm_key, error = self.landmark(text, instr_id)
        if has_lm is None:
            self.drop(order, instr_id, ep, "landmark_unparseable", error)
            return None
        protocol = RefProtocol.LOCALIZED if has_lm else RefProtocol.COVERAGE
        if protocol.value not in refs:
            try:
                refs[protocol.value] = compute_reference(
                    scan.graph, ep.path, ctx.room.viewpoints, scan.visibility,
                    protocol=protocol.value, target_obj_id=ep.obj_id)
            except (ValueError, KeyError) as exc:
                refs[protocol.value] = str(exc)
        ref = refs[protocol.value]
        if isinstance(ref, str):
            self.drop(order, instr_id, ep, "reference_unavailable", f"{protocol.value}: {ref}")
            return None
        if not ref.passes(self.cfg.min_coverage):
            self.drop(order, instr_id, ep, "coverage_below_min",
                      f"{protocol.value} reference coverage {ref.coverage:.4f} < "
                      f"{self.cfg.min_coverage}")
            return None
        return _Job(order=order, ep=ep, ctx=ctx, text=text, span=span, instr_id=instr_id,
                    has_landmark=has_lm, landmark_key=lm_key, ref=ref)

    def finish(self, job: _Job) -> None:
        """The pair of an accepted job, or its drop named after its last rejection."""
        last = job.attempts[-1]
        ep, ctx, ref, instr_id = job.ep, job.ctx, job.ref, job.instr_id
        if last.cause != "accepted":
            self.drop(job.order, instr_id, ep, REJECTION_CAUSES[last.cause],
                      f"no accepted rewrite in {len(job.attempts)} attempts; last: {last.cause}"
                      + (f" ({last.detail})" if last.detail else ""), job.attempts)
            return
        assert last.candidate is not None and last.instruction is not None
        found_prov = {**self.base_provenance, "source": "reverie-instruction",
                      "landmark_key": job.landmark_key}
        nf_prov = {**self.base_provenance, "source": "rewrite-and-verify",
                   "landmark_key": job.landmark_key, "rewriter_key": last.key,
                   "rewriter_sample_index": last.sample_index,
                   "original_instruction": job.text, "original_target": job.span.phrase,
                   "new_target_answer": last.candidate,
                   "avoid_objects": [*ctx.avoid, *job.blacklist], "blacklisted": job.blacklist,
                   "verifier_max_score": last.score}
        protocol = RefProtocol.LOCALIZED if job.has_landmark else RefProtocol.COVERAGE

        def entry(iid: str, text: str, target: str, label: str,
                  prov: dict[str, Any]) -> DatasetEntry:
            return DatasetEntry(
                instr_id=iid, pair_id=instr_id, reverie_id=ep.id, split=self.split,
                scan=ep.scan, start=ep.path[0], heading=ep.heading, instruction=text,
                target=target, obj_id=ep.obj_id, obj_name=ctx.obj_name, label=label,
                path=ep.path, target_room=ctx.room.id, reach_path=ref.reach_path,
                reach_length=ref.reach_length, explore_path=ref.explore_path,
                explore_length=ref.explore_length, reference_coverage=ref.coverage,
                protocol=protocol.value, has_landmark=job.has_landmark, provenance=prov)

        self.entries.append((job.order, entry(instr_id, job.text, job.span.phrase, "FOUND",
                                              found_prov)))
        self.entries.append((job.order, entry(f"{instr_id}_nf", last.instruction,
                                              normalize_candidate(last.candidate), "NOT_FOUND",
                                              nf_prov)))
        self.audit[instr_id] = {"room_viewpoints": list(ctx.room_vps),
                                "region": ctx.room.region_name, "avoid_objects": list(ctx.avoid),
                                "blacklisted": job.blacklist, "verifier_max_score": last.score,
                                "attempts": len(job.attempts)}

    # -- the split ------------------------------------------------------------------------
    def run(self, progress: Callable[[Sequence[ReverieEpisode]], Any] | None) -> SplitResult:
        episodes = self.world.reverie_episodes(self.split)
        source: list[tuple[str, str]] = []
        jobs: list[_Job] = []
        order = 0
        for ep in (progress(episodes) if progress else episodes):
            scan = self.world.scan(ep.scan)
            names = scan.object_names()
            source.extend((t, object_phrase(names.get(ep.obj_id, ""))) for t in ep.instructions)
            ctx = _episode_context(scan, ep)
            refs: dict[str, Reference | str] = {}
            for k, text in enumerate(ep.instructions):
                if isinstance(ctx, _EpisodeContext):
                    job = self.prepare_instruction(order, scan, ep, ctx, k, text, refs)
                    if job is not None:
                        jobs.append(job)
                else:
                    self.drop(order, f"{ep.id}_{k}", ep, *ctx)
                order += 1
        self.rewrite_and_verify(jobs)
        for job in jobs:
            self.finish(job)
        counts = {"episodes": len(episodes), "instructions": order,
                  "landmark_calls": self.calls["landmark_calls"],
                  "rewriter_calls": self.calls["rewriter_calls"],
                  "verifier_calls": self.calls["verifier_calls"]}
        # Stable sorts by instruction order: a pair's FOUND stays before its NF.
        entries = [e for _, e in sorted(self.entries, key=lambda oe: oe[0])]
        drops = [d for _, d in sorted(self.drops, key=lambda od: od[0])]
        return SplitResult(split=self.split, entries=tuple(entries), drops=tuple(drops),
                           rejections=dict(self.rejections), counts=counts,
                           source=tuple(source), audit_context=self.audit, usage=self.usage)


def build_split(world: WorldLike, split: str, llm: CachedLLM, verifier: Verifier,
                config: BuildConfig | None = None, *,
                progress: Callable[[Sequence[ReverieEpisode]], Any] | None = None
                ) -> SplitResult:
    """Build one split's FOUND/NF pairs in memory (nothing is written; see ``output``).

    Never raises for bad input: every instruction is either kept as a pair or recorded as a
    ``Drop``. Raises ``BuildError`` when the LLM backend fails (not a refusal), and the LLM
    layer's ``CacheMissError`` in replay-only mode.
    """
    return _Builder(world, split, llm, verifier, config or BuildConfig()).run(progress)


def entry_json(entries: Sequence[DatasetEntry]) -> str:
    """The dataset file's text: a JSON list, 1-space indented, canonical (keys sorted)."""
    return canonical_json([e.to_dict() for e in entries], indent=1) + "\n"
