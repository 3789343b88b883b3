"""Parsing a VLM reply into a grid cell and a confidence, strictly first, then forgivingly.

A 2B model does not always honour the output contract (and not every server constrains decoding),
so the parser accepts a few harmless deviations: code fences, surrounding prose or a ``<think>``
block, other letter case, spaces or underscores instead of hyphens, swapped word order, synonyms
("middle", "centre", "upper left corner") and a few key synonyms. Anything it cannot map to exactly
one cell (or ``not_visible``) is ``valid=False`` with a reason. Confidence must be a finite number
in [0, 1]; NaN, infinities, booleans and out-of-range values are invalid. It never raises.

Every scan is linear in the reply's length (and the reply is bounded): no regular expression here
has two quantifiers that can match the same characters, so adversarial text (long runs of spaces
after a key, unclosed ``<think>`` blocks, thousands of braces) cannot make it backtrack.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

from jaxfly.grounding.grid import NOT_VISIBLE, GridSpec, cell_names, col_words, row_words

MAX_REPLY_CHARS = 20_000  # a contract reply is ~50 characters; anything huge is not an answer
_MAX_JSON_ATTEMPTS = 256  # bounds the work of the forgiving scan on adversarial input
# ... and so does the text the decoder may read in all: each attempt can read to the end (nested,
# unclosed objects), so attempts alone would allow 256 readings of the whole reply.
_MAX_JSON_SCAN_CHARS = 4 * MAX_REPLY_CHARS

_REGION_KEYS = ("region", "cell", "grid_cell", "area", "location", "position")
_CONFIDENCE_KEYS = ("confidence", "conf", "score", "probability")
_NOT_VISIBLE_WORDS = frozenset(
    "not-visible notvisible not-in-view not-in-image not-found not-present invisible absent "
    "none nothing no".split()
)
_FILLER_WORDS = frozenset(
    {"the", "of", "in", "image", "frame", "cell", "region", "area", "part", "side", "corner"}
)
_CENTRE_WORDS = ("center", "centre", "middle", "mid", "central")
# A key and its separator; the value after it is read by _key_values without backtracking.
_KEY = re.compile(r"\b([a-z_]+)\b(?=\W{0,3}[:=])", re.IGNORECASE)
_NON_WORD = re.compile(r"\W{0,3}")
_SPACES = re.compile(r"\s*")
_VALUE_CHARS = re.compile(r"[A-Za-z0-9 ._+\-]*")
_TERMINATORS = frozenset(",;}\n")


@dataclasses.dataclass(frozen=True)
class ParsedReply:
    """A parsed reply.

    Attributes:
        valid: whether the reply honoured the contract (possibly after forgiving fixes).
        region: canonical region name (a cell name or ``not_visible``); None when invalid.
        cell: row-major cell index; -1 for ``not_visible`` or an invalid reply.
        confidence: the reported confidence (NaN when missing or unreadable).
        reason: ``"ok"``, or why the reply was rejected.
        strict: True when the reply was exactly the contract (no forgiving fix was needed).
    """

    valid: bool
    region: str | None
    cell: int
    confidence: float
    reason: str
    strict: bool = False

    @property
    def visible(self) -> bool:
        """True when the reply names a cell (the referent was reported visible)."""
        return self.valid and self.cell >= 0


def _invalid(reason: str, confidence: float = math.nan) -> ParsedReply:
    return ParsedReply(False, None, -1, confidence, reason)


def _word_aliases(words: tuple[str, ...]) -> dict[str, str]:
    """Maps alias -> canonical word for one axis (rows or columns)."""
    aliases = {w.replace("-", ""): w for w in words}
    if "center" in words or "middle" in words:
        centre = "center" if "center" in words else "middle"
        aliases.update({w: centre for w in _CENTRE_WORDS})
    # "upper"/"lower" mean top/bottom unless the grid uses them as rows of their own (5 x 5).
    if "top" in words and "upper" not in words:
        aliases["upper"] = "top"
    if "bottom" in words and "lower" not in words:
        aliases["lower"] = "bottom"
    if "far-left" in words:
        aliases.update({"leftmost": "far-left", "rightmost": "far-right"})
    return aliases


def normalise_region(raw: str, grid: GridSpec) -> str | None:
    """Maps a loosely written region name to a canonical name, or None if not exactly one fits."""
    text = re.sub(r"[\s_/]+", "-", raw.strip().strip("\"'.!").lower())
    text = re.sub(r"-+", "-", text).strip("-")
    if text in _NOT_VISIBLE_WORDS:
        return NOT_VISIBLE
    names = cell_names(grid)
    if text in names:
        return text
    text = text.replace("far-left", "farleft").replace("far-right", "farright")
    tokens = [t for t in text.split("-") if t and t not in _FILLER_WORDS]
    rows = _word_aliases(row_words(grid))
    cols = _word_aliases(col_words(grid))
    if len(tokens) == 1:
        tokens = [tokens[0], tokens[0]] if tokens[0] in _CENTRE_WORDS else tokens
    if len(tokens) != 2:
        return None
    found = set()
    for row_token, col_token in (tokens, tokens[::-1]):
        if row_token in rows and col_token in cols:
            row = row_words(grid).index(rows[row_token])
            col = col_words(grid).index(cols[col_token])
            found.add(names[row * grid.cols + col])
    return found.pop() if len(found) == 1 else None


def _read_confidence(value: object) -> float | None:
    """The confidence as a float if it is a number or numeric string, else None."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


def _json_objects(text: str) -> list[dict]:
    """Every JSON object embedded in ``text`` (left to right), found with a bounded scan."""
    decoder = json.JSONDecoder()
    found, index, attempts, scanned = [], 0, 0, 0
    while attempts < _MAX_JSON_ATTEMPTS and scanned < _MAX_JSON_SCAN_CHARS:
        start = text.find("{", index)
        if start < 0:
            break
        attempts += 1
        try:
            obj, end = decoder.raw_decode(text, start)
        except json.JSONDecodeError as err:
            scanned += err.pos - start + 1  # it read up to where it failed
            index = start + 1
            continue
        except (ValueError, RecursionError):
            scanned += len(text) - start  # no position: count it as read to the end
            index = start + 1
            continue
        scanned += end - start
        if isinstance(obj, dict):
            found.append(obj)
        index = end
    return found


def _lookup(obj: dict, keys: tuple[str, ...]) -> tuple[bool, object]:
    lowered = {str(k).strip().lower(): v for k, v in obj.items()}
    for key in keys:
        if key in lowered:
            return True, lowered[key]
    return False, None


def _from_fields(region_raw: object, confidence_raw: object, grid: GridSpec) -> ParsedReply:
    if not isinstance(region_raw, str):
        return _invalid(f"region is {type(region_raw).__name__}, not a string")
    region = normalise_region(region_raw, grid)
    if region is None:
        return _invalid(f"region {region_raw[:40]!r} is not one of the {grid.n_cells} cell names")
    confidence = _read_confidence(confidence_raw)
    if confidence is None:
        return _invalid(f"confidence {str(confidence_raw)[:40]!r} is not a number")
    if not math.isfinite(confidence):
        return _invalid("confidence is not finite", confidence)
    if not 0.0 <= confidence <= 1.0:
        return _invalid(f"confidence {confidence:g} outside [0, 1]", confidence)
    cell = -1 if region == NOT_VISIBLE else cell_names(grid).index(region)
    return ParsedReply(True, region, cell, confidence, "ok")


def _parse_strict(text: str, grid: GridSpec) -> ParsedReply | None:
    """The exact contract, or None when the forgiving path has to look."""
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if not isinstance(obj, dict) or set(obj) != {"region", "confidence"}:
        return None
    if obj["region"] not in (*cell_names(grid), NOT_VISIBLE):
        return None
    parsed = _from_fields(obj["region"], obj["confidence"], grid)
    return dataclasses.replace(parsed, strict=True) if parsed.valid else parsed


def _strip_think(text: str) -> str:
    """``text`` without its ``<think>...</think>`` blocks (an unclosed one is kept), linearly."""
    lowered, out, index = text.lower(), [], 0
    while (start := lowered.find("<think>", index)) >= 0:
        end = lowered.find("</think>", start + 7)
        if end < 0:
            break
        out.append(text[index:start])
        out.append(" ")
        index = end + 8
    out.append(text[index:])
    return "".join(out)


def _value_after(text: str, sep_end: int) -> tuple[str, int] | None:
    """The value after a key's separator and the end of the pair, or None if there is none."""
    n = len(text)
    i = _SPACES.match(text, sep_end).end()
    i += i < n and text[i] == '"'
    run_end = _VALUE_CHARS.match(text, i).end()
    j = run_end + (run_end < n and text[run_end] == '"')
    tail_end = _SPACES.match(text, j).end()
    if tail_end < n and text[tail_end] in _TERMINATORS:
        end = tail_end + 1
    elif tail_end == n:
        end = n
    elif (newline := text.rfind("\n", j, tail_end)) >= 0:
        end = newline + 1
    else:
        return None
    # Before a closing quote the value keeps its trailing spaces, as the regex's lazy value did.
    value = text[i:run_end] if j > run_end else text[i:run_end].rstrip()
    return (value, end) if value.strip() else None  # spaces alone: no value


def _key_values(text: str) -> dict[str, str]:
    r"""``key: value`` pairs, as ``key\W{0,3}[:=]\s*"?value"?\s*[,;}\n|end]`` finds them.

    Read by hand instead of with that one regular expression: the spaces before, inside and after
    a value would be matched three ways, and a long run of them (``confidence:``, thousands of
    spaces, then no terminator) backtracks in cubic time. A value run stops at the next ``:`` or
    ``=``, so the runs of different keys never overlap and the whole scan is linear. As with
    ``finditer``, the search resumes after a pair's terminator and the last pair of a key wins.
    """
    fields: dict[str, str] = {}
    pos = 0
    while (match := _KEY.search(text, pos)) is not None:
        pos = match.start() + 1
        gap = _NON_WORD.match(text, match.end()).end()
        # The separator is the last ':' or '=' of the (at most 3) non-word characters, then
        # the earlier ones: the order the regex's backtracking tried them in.
        for sep in range(min(gap, len(text) - 1), match.end() - 1, -1):
            if text[sep] in ":=" and (found := _value_after(text, sep + 1)) is not None:
                fields[match.group(1).lower()] = found[0]
                pos = found[1]
                break
    return fields


def _parse_forgiving(text: str, grid: GridSpec) -> ParsedReply:
    text = _strip_think(text).replace("```json", " ").replace("```", " ")
    candidates = [o for o in _json_objects(text) if _lookup(o, _REGION_KEYS)[0]]
    if candidates:
        obj = candidates[-1]  # reasoning or an echoed example comes first, the answer last
        has_confidence, confidence = _lookup(obj, _CONFIDENCE_KEYS)
        if not has_confidence:
            return _invalid("the JSON object has no confidence")
        return _from_fields(_lookup(obj, _REGION_KEYS)[1], confidence, grid)
    fields = _key_values(text)
    region = next((fields[k] for k in _REGION_KEYS if k in fields), None)
    confidence = next((fields[k] for k in _CONFIDENCE_KEYS if k in fields), None)
    if region is None:
        return _invalid("no region found in the reply")
    if confidence is None:
        return _invalid("no confidence found in the reply")
    return _from_fields(region, confidence, grid)


def parse_reply(text: object, grid: GridSpec) -> ParsedReply:
    """Parses a VLM reply against the contract of ``grid``; never raises.

    Args:
        text: the reply's text (anything; non-strings are invalid).
        grid: the grid the prompt described.

    Returns:
        A ParsedReply; ``valid=False`` carries the reason.
    """
    if not isinstance(text, str):
        return _invalid(f"reply is {type(text).__name__}, not text")
    if not text.strip():
        return _invalid("empty reply")
    if len(text) > MAX_REPLY_CHARS:
        return _invalid(f"reply of {len(text)} characters is too long to be an answer")
    try:
        strict = _parse_strict(text.strip(), grid)
        return strict if strict is not None else _parse_forgiving(text, grid)
    except Exception as err:  # noqa: BLE001 - the parser's contract is to never raise
        return _invalid(f"unparseable reply ({type(err).__name__})")
