"""The one answer parser for every judge: strict JSON (code fences and prose around a single object tolerated), validated per technique."""

from __future__ import annotations

import json
import re
from typing import Any

TECHNIQUES: tuple[str, ...] = ("single", "pairwise", "window", "probe")
LABELS: tuple[str, ...] = ("failure", "not_failure")
PREFERENCES: tuple[str, ...] = ("i>j", "i<j")
CONFIDENCES: tuple[int, ...] = (1, 2, 3, 4, 5)
# Appended to the prompt for the one retry after an unparsable answer (paper: "retried once with
# an added reminder to return strict JSON only").
REMINDER = ("\n\nReminder: your previous answer could not be parsed. Answer with ONE strict JSON object "
            "only, with exactly the fields asked for: no markdown, no code fences, no text before or after it.")

_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)


class ParseError(ValueError):
    """An answer that is not one JSON object with the technique's fields; the message says why."""


def check_technique(technique: str) -> str:
    if technique not in TECHNIQUES:
        raise ValueError(f"unknown technique {technique!r}; accepted techniques: {list(TECHNIQUES)}")
    return technique


def extract_object(text: str) -> dict[str, Any]:
    """The single JSON object in ``text``: the whole text, else the inside of a code fence, else the
    first ``{...}`` that decodes (prose before or after it ignored)."""
    if not isinstance(text, str):
        raise ParseError(f"the answer is {type(text).__name__}, not text")
    s = text.strip()
    if not s:
        raise ParseError("the answer is empty")
    candidates = [s] + [m.strip() for m in _FENCE.findall(s)]
    for c in candidates:
        try:
            obj = json.loads(c)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            return obj
        raise ParseError(f"the answer is a JSON {type(obj).__name__}, not an object")
    decoder = json.JSONDecoder()
    found: list[dict[str, Any]] = []
    i = s.find("{")
    while i != -1:
        try:
            obj, end = decoder.raw_decode(s, i)
        except json.JSONDecodeError:
            i = s.find("{", i + 1)
            continue
        if isinstance(obj, dict):
            found.append(obj)
        i = s.find("{", end)
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        raise ParseError(f"the answer holds {len(found)} JSON objects, not one")
    raise ParseError(f"no JSON object in the answer {s[:80]!r}")


def _confidence(obj: dict[str, Any]) -> int | None:
    c = obj.get("confidence")
    if c is None:
        return None
    if isinstance(c, str) and c.strip().isdigit():
        c = int(c.strip())
    if isinstance(c, bool) or not isinstance(c, (int, float)) or c not in CONFIDENCES:
        raise ParseError(f"confidence {c!r} is not one of {list(CONFIDENCES)}")
    return int(c)


def _label(obj: dict[str, Any]) -> str:
    if "label_raw" in obj:
        raw = obj["label_raw"]
        label = raw.strip().lower().replace("-", "_").replace(" ", "_") if isinstance(raw, str) else raw
        if label not in LABELS:
            raise ParseError(f"label_raw {raw!r} is not one of {list(LABELS)}")
        return label
    if "label_signed" in obj:  # the paper's window answer: -1 failure, 1 not failure
        v = obj["label_signed"]
        if v in (-1, "-1"):
            return "failure"
        if v in (1, "1"):
            return "not_failure"
        raise ParseError(f"label_signed {v!r} is not one of [-1, 1]")
    raise ParseError(f"no label_raw field (fields: {sorted(obj)})")


def parse_answer(technique: str, text: str, options: list[str] | tuple[str, ...] | None = None) -> dict[str, Any]:
    """The validated answer: single/window ``{"label": "failure"|"not_failure", "confidence", "explanation"}``;
    pairwise ``{"pref": "i>j"|"i<j", ...}``; probe ``{"answer": <one of options>, ...}``.
    Raises :class:`ParseError` naming what is wrong."""
    check_technique(technique)
    obj = extract_object(text)
    out: dict[str, Any] = {"confidence": _confidence(obj), "explanation": str(obj.get("explanation_short", ""))}
    if technique in ("single", "window"):
        out["label"] = _label(obj)
    elif technique == "pairwise":
        raw = obj.get("pref_label", obj.get("label_raw"))
        pref = raw.replace(" ", "") if isinstance(raw, str) else raw
        if pref not in PREFERENCES:
            raise ParseError(f"pref_label {raw!r} is not one of {list(PREFERENCES)}")
        out["pref"] = pref
    else:
        if options is None:
            raise ValueError("a probe answer needs the allowed object options")
        raw = obj.get("answer_object")
        if not isinstance(raw, str):
            raise ParseError(f"answer_object {raw!r} is not an object name (fields: {sorted(obj)})")
        by_norm = {_norm(o): o for o in options}
        if _norm(raw) not in by_norm:
            raise ParseError(f"answer_object {raw!r} is not one of {list(options)}")
        out["answer"] = by_norm[_norm(raw)]
    return out


def _norm(name: str) -> str:
    return name.strip().lower().replace("_", " ")
