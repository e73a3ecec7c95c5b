"""Target phrases: REVERIE's target in the instruction, the avoid list, and the rewrite check.

REVERIE has no target-phrase field, so this module derives it. It owns four definitions the
rest of the builder relies on:

* ``object_phrase(name)``: a BBox object name as words (``bath#cabinet`` -> ``bath cabinet``,
  ``table w/ clutter`` -> ``table``).
* ``find_target(instruction, name)``: where the instruction writes the target (the full phrase,
  else its head word), as a span of word tokens; ``None`` when it does not write it at all.
* ``avoid_conflict(candidate, avoid)``: whether a proposed replacement is the same kind of
  object as one on the avoid list.
* ``check_rewrite(...)``: whether a rewrite changed only the target phrase and its verb.

Words are lower-cased runs of ASCII letters and digits (``[a-z0-9]+``); punctuation, case and
spacing never count as a change. Plurals are compared through ``singular``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = [
    "DETERMINERS",
    "REWRITE_CHECK_REASONS",
    "TargetSpan",
    "avoid_conflict",
    "check_rewrite",
    "find_target",
    "head_word",
    "normalize_candidate",
    "object_phrase",
    "singular",
    "words",
]

#: Words that may open a noun phrase; they belong to the target span when right before it.
DETERMINERS = frozenset({"the", "a", "an", "this", "that", "these", "those", "some", "my",
                         "your", "his", "her", "its", "their", "our", "all", "any"})

# A match right after one of these (before its determiner) is more likely a landmark
# ("the bathroom with the sink") than the target ("clean the sink").
_RELATIONS = frozenset({"with", "by", "near", "beside", "besides", "to", "of", "on", "under",
                        "above", "below", "behind", "from", "in", "at", "over", "between",
                        "across", "opposite", "against", "underneath", "beneath", "past",
                        "toward", "towards", "into", "onto", "inside", "outside"})

# Words after which an object name turns into a qualifier ("ceiling inset for fan").
_PREPOSITIONS = frozenset({"for", "of", "with", "w", "on", "in", "from", "at", "by"})

_WORD_RE = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    """Lower-cased word tokens (``[a-z0-9]+``) of a text."""
    return _WORD_RE.findall(text.lower())


def singular(word: str) -> str:
    """A crude English singular, enough to compare plural and singular object nouns.

    ``-ies`` -> ``-y``; ``-ches``/``-shes``/``-xes``/``-sses``/``-zes`` drop ``es``; other
    ``-s`` (not ``-ss``, ``-us``, ``-is``) drop ``s``. Words of three letters or fewer are kept.
    """
    w = word.lower()
    if len(w) <= 3:
        return w
    if w.endswith("ies") and len(w) > 4:
        return w[:-3] + "y"
    if w.endswith(("ches", "shes", "xes", "sses", "zes")):
        return w[:-2]
    if w.endswith("s") and not w.endswith(("ss", "us", "is")):
        return w[:-1]
    return w


def object_phrase(name: str) -> str:
    """A REVERIE BBox object name as plain words.

    ``#`` and ``_`` join compound words (``bath#cabinet`` -> ``bath cabinet``); a clutter note
    after ``w/`` or ``/w`` and anything in parentheses is dropped (``table w/ clutter`` ->
    ``table``); the rest is lower-cased to ``[a-z0-9]+`` words joined by one space. An empty
    result (a name of punctuation only) is ``""``.
    """
    text = name.lower()
    text = re.sub(r"\(.*?\)", " ", text)
    text = re.split(r"\s+w/|\s*/w\b|\bw/", text, maxsplit=1)[0]
    text = text.replace("#", " ").replace("_", " ")
    return " ".join(words(text))


def head_word(phrase: str) -> str:
    """The head noun of an object phrase: its last word before any preposition.

    ``bath cabinet`` -> ``cabinet``; ``ceiling inset for fan`` -> ``inset``; ``""`` -> ``""``.
    """
    ws = words(phrase)
    for i, w in enumerate(ws):
        if i > 0 and w in _PREPOSITIONS:
            ws = ws[:i]
            break
    return ws[-1] if ws else ""


def normalize_candidate(text: str) -> str:
    """A rewriter's ``new_target_object`` as an object phrase: words, leading determiners
    dropped (``'The mirror.'`` -> ``mirror``)."""
    ws = words(text)
    while ws and ws[0] in DETERMINERS:
        ws = ws[1:]
    return " ".join(ws)


@dataclass(frozen=True)
class TargetSpan:
    """Where an instruction names its target, in word-token indices (``words(instruction)``).

    start: first token of the span: the noun phrase's determiner when it has one (then the
        modifiers between it and the noun belong to the span), else the first object word.
    noun_start: first token of the object words themselves.
    end: one past the last token.
    phrase: the object words as written in the instruction (``"bath cabinets"``).
    how: ``"name"`` (the whole object phrase matched) or ``"head"`` (only its head word).
    """

    start: int
    noun_start: int
    end: int
    phrase: str
    how: str


def _matches(tokens: Sequence[str], i: int, phrase: Sequence[str]) -> int:
    """Length in tokens of a match of ``phrase`` at ``tokens[i]``, else 0.

    Words compare by ``singular``. A multi-word phrase also matches written as one token
    (``trash can`` ~ ``trashcan``).
    """
    n = len(phrase)
    if i + n <= len(tokens) and all(singular(tokens[i + k]) == singular(phrase[k])
                                    for k in range(n)):
        return n
    if n > 1 and singular(tokens[i]) == singular("".join(phrase)):
        return 1
    return 0


_CLAUSE_BREAKS = frozenset({"and", "then", "or", "but", "please", "me"})


def _phrase_start(tokens: Sequence[str], noun: int, max_modifiers: int) -> int:
    """Start of the noun phrase ending in ``tokens[noun]``: the nearest determiner at most
    ``max_modifiers`` words before the noun, with no relation word or clause break between;
    else the noun itself."""
    for j in range(noun - 1, max(-1, noun - 2 - max_modifiers), -1):
        if tokens[j] in DETERMINERS:
            return j
        if tokens[j] in _RELATIONS or tokens[j] in _CLAUSE_BREAKS:
            break
    return noun


def find_target(instruction: str, name: str, max_modifiers: int = 3) -> TargetSpan | None:
    """Where ``instruction`` names the REVERIE target object ``name`` (a BBox name).

    Definition (REVERIE has no target-phrase field):

    1. ``phrase = object_phrase(name)``; look for it as consecutive word tokens, each compared
       by ``singular`` (so ``towels`` matches ``towel``; ``trash can`` also matches the single
       token ``trashcan``).
    2. If it never occurs and has more than one word, look for its head word alone
       (``bath cabinet`` -> ``cabinet``; ``how="head"``).
    3. Among several occurrences, the first one whose preceding word (before an optional
       determiner) is not a relation word such as ``with``, ``near`` or ``on`` wins, since
       those mark landmarks ("the bathroom with the sink"); if every one follows a relation
       word, the first.
    4. The span is the target's noun phrase: it starts at the nearest determiner (``the``,
       ``a``, ``this``, ...) at most ``max_modifiers`` words before the match, so modifiers
       describing the old object belong to it ("the small stainless steel sink"); with no such
       determiner (or a relation word, ``and``, ``then``, ``me`` before one) it starts at the
       match.

    Returns ``None`` when neither the phrase nor its head word occurs: the instruction then
    refers to the object by another word (``sofa`` for ``couch``) and the target is not
    well defined for substitution.
    """
    phrase = words(object_phrase(name))
    if not phrase:
        return None
    tokens = words(instruction)
    attempts: list[tuple[list[str], str]] = [(phrase, "name")]
    head = head_word(" ".join(phrase))
    if len(phrase) > 1 and head:
        attempts.append(([head], "head"))
    for pattern, how in attempts:
        spans: list[TargetSpan] = []
        for i in range(len(tokens)):
            n = _matches(tokens, i, pattern)
            if n:
                start = _phrase_start(tokens, i, max_modifiers)
                spans.append(TargetSpan(start=start, noun_start=i, end=i + n,
                                        phrase=" ".join(tokens[i:i + n]), how=how))
        if spans:
            for s in spans:
                if s.start == 0 or tokens[s.start - 1] not in _RELATIONS:
                    return s
            return spans[0]
    return None


def avoid_conflict(candidate: str, avoid: Iterable[str]) -> str | None:
    """The avoid-list entry a candidate replacement collides with, else ``None``.

    The rewriter prompt asks for an object that "doesn't look like any objects (should be
    different type) in avoid_objects". Here two phrases are the same type when their whole
    phrases are equal or their head words are (both compared by ``singular``): avoiding
    ``fan`` rules out ``exhaust fan``, avoiding ``table lamp`` rules out ``lamp``, but avoiding
    ``table`` allows ``table lamp``. An empty candidate collides with everything (``""``).
    """
    cand = normalize_candidate(candidate)
    if not cand:
        return ""
    c_full = " ".join(singular(w) for w in cand.split())
    c_head = singular(head_word(cand))
    for a in avoid:
        phrase = object_phrase(a)
        if not phrase:
            continue
        if " ".join(singular(w) for w in phrase.split()) == c_full \
                or singular(head_word(phrase)) == c_head:
            return a
    return None


#: Reason codes of ``check_rewrite``, each a way of changing more (or less) than the target.
REWRITE_CHECK_REASONS = ("rewrite_unchanged", "rewrite_outside_target", "rewrite_kept_target",
                         "rewrite_new_target_missing", "rewrite_too_long",
                         "rewrite_left_old_modifiers")


def check_rewrite(original: str, rewritten: str, span: TargetSpan, new_target: str,
                  max_verb_words: int = 3) -> str | None:
    """``None`` if ``rewritten`` changes only the target phrase and its verb, else a reason.

    The paper's rule ("you can only replace the target object and the verb about it"), made
    precise on word tokens ``o = words(original)``, ``n = words(rewritten)``:

    * Strip the longest common prefix and then the longest common suffix (not overlapping the
      prefix). What is left is the changed region ``o[a:b]`` of the original and ``n[a:c]`` of
      the rewrite.
    * The editable window of the original is the target span (its determiner included) plus at
      most ``max_verb_words`` words right before it, where the verb stands ("turn on the lamp").

    Rejections, checked in this order:

    * ``rewrite_unchanged``: ``o == n``.
    * ``rewrite_outside_target``: the changed region ``o[a:b]`` (or, for a pure insertion, the
      insertion point ``a``) is not inside the editable window.
    * ``rewrite_kept_target``: no word of the target's object words was changed (the rewrite
      only added words around it).
    * ``rewrite_new_target_missing``: the new target's words (``normalize_candidate``) do not
      occur in the rewrite overlapping ``n[a:c]``.
    * ``rewrite_too_long``: ``c - a > max_verb_words + 1 + len(new target words)``, i.e. more
      was written in than a verb, a determiner and the new object.
    * ``rewrite_left_old_modifiers``: the rewrite kept the target's determiner and modifiers and
      wrote a new determiner after them ("roll the big ball" -> "roll the big the mirror").
    """
    o, n = words(original), words(rewritten)
    if o == n:
        return "rewrite_unchanged"
    a = 0
    while a < len(o) and a < len(n) and o[a] == n[a]:
        a += 1
    s = 0
    while s < len(o) - a and s < len(n) - a and o[len(o) - 1 - s] == n[len(n) - 1 - s]:
        s += 1
    b, c = len(o) - s, len(n) - s
    lo, hi = max(0, span.start - max_verb_words), span.end
    if not (lo <= a and b <= hi):
        return "rewrite_outside_target"
    if not (b > a and a < span.end and b > span.noun_start):
        return "rewrite_kept_target"
    target = normalize_candidate(new_target).split()
    if not target:
        return "rewrite_new_target_missing"
    hit = False
    for i in range(len(n) - len(target) + 1):
        if all(singular(n[i + k]) == singular(target[k]) for k in range(len(target))) \
                and i < c and i + len(target) > a:
            hit = True
            break
    if not hit:
        return "rewrite_new_target_missing"
    if c - a > max_verb_words + 1 + len(target):
        return "rewrite_too_long"
    if span.start < a <= span.noun_start and o[span.start] in DETERMINERS \
            and n[a] in DETERMINERS:
        return "rewrite_left_old_modifiers"
    return None
