"""Grid names, prompt, schema, GBNF grammar and the reply parser."""

from __future__ import annotations

import json
import math
import random
import re
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfly.grounding.grid import (
    GRID_MODES,
    NOT_VISIBLE,
    GridSpec,
    axis_centres,
    axis_starts,
    cell_name,
    cell_names,
    cell_of_pixel,
    get_grid_mode,
)
from jaxfly.grounding.parse import MAX_REPLY_CHARS, ParsedReply, _key_values, parse_reply
from jaxfly.grounding.prompt import build_prompt, gbnf_grammar, region_choices, response_schema

G3, G5, G1 = GRID_MODES["3x3"], GRID_MODES["5x5"], GRID_MODES["1x1"]


def test_cell_names_of_the_paper_grid():
    assert cell_names(G3) == (
        "top-left",
        "top-center",
        "top-right",
        "middle-left",
        "center",
        "middle-right",
        "bottom-left",
        "bottom-center",
        "bottom-right",
    )
    assert len(set(cell_names(G5))) == 25 and cell_name(G5, 12) == "center"
    assert cell_names(G1) == ("center",)


@pytest.mark.parametrize("length, n", [(640, 3), (480, 3), (640, 5), (481, 5), (7, 7 - 4), (5, 5)])
def test_axis_split_matches_the_pixel_rule(length, n):
    # Reference: pixel i belongs to cell floor((i + 0.5) n / L); boundaries where that changes.
    owner = [math.floor((i + 0.5) * n / length) for i in range(length)]
    starts = [owner.index(c) for c in range(n)] + [length]
    assert list(axis_starts(length, n)) == starts
    for c, centre in enumerate(axis_centres(length, n)):
        lo, hi = starts[c], starts[c + 1]
        assert abs(centre - (lo + hi - 1) / 2) <= 0.5  # the centre lies within the cell


def test_axis_split_is_symmetric_and_cell_of_pixel_agrees():
    starts = axis_starts(640, 3)
    assert [b - a for a, b in zip(starts[:-1], starts[1:], strict=True)] == [213, 214, 213]
    for u, v, cell in [(0, 0, 0), (639, 479, 8), (319.5, 239.5, 4), (212, 300, 3), (213, 300, 4)]:
        assert cell_of_pixel(G3, 640, 480, u, v) == cell


def test_grid_modes_and_errors():
    assert get_grid_mode("pixel").readout == "pixel"
    with pytest.raises(ValueError, match="unknown grid mode"):
        get_grid_mode("4x4")
    with pytest.raises(ValueError, match="cell names"):
        GridSpec(4, 4)


def test_prompt_describes_grid_in_words_with_the_contract():
    prompt = build_prompt("  go to   the trash bin ", G3)
    assert '"go to the trash bin"' in prompt
    assert "not drawn on the image" in prompt
    for name in cell_names(G3):
        assert name in prompt
    assert NOT_VISIBLE in prompt and '"region"' in prompt and '"confidence"' in prompt
    with pytest.raises(ValueError, match="empty"):
        build_prompt("   ", G3)
    with pytest.raises(ValueError, match="characters"):
        build_prompt("x" * 501, G3)


def test_schema_lists_exactly_the_regions():
    schema = response_schema(G3)
    assert schema["properties"]["region"]["enum"] == [*cell_names(G3), NOT_VISIBLE]
    assert schema["required"] == ["region", "confidence"]
    assert schema["properties"]["confidence"] == {"type": "number", "minimum": 0, "maximum": 1}
    json.dumps(schema)  # serialisable as sent


# --- a minimal GBNF interpreter (literals, [classes], rule refs, "?" and "|"): enough to check
# that the grammar text means what we think, independently of how it was generated.
_TOKEN = re.compile(
    r'\s*(?:(?P<lit>"(?:\\.|[^"\\])*")|(?P<cls>\[[^\]]*\])|(?P<ref>[a-z][a-z0-9-]*)'
    r"|(?P<alt>\|)|(?P<opt>\?))"
)


def _load_gbnf(text):
    rules = {}
    for line in text.strip().splitlines():
        name, body = line.split("::=", 1)
        alternatives, seq, pos = [], [], 0
        while pos < len(body.rstrip()):
            m = _TOKEN.match(body, pos)
            assert m, f"cannot tokenise {body[pos:]!r}"
            pos = m.end()
            if m["alt"]:
                alternatives.append(seq)
                seq = []
            elif m["opt"]:
                seq[-1] = ("opt", seq[-1])
            elif m["lit"]:
                seq.append(("lit", json.loads(m["lit"])))
            elif m["cls"]:
                seq.append(("cls", re.compile(m["cls"].replace(r"\t", "\t"))))
            else:
                seq.append(("ref", m["ref"]))
        alternatives.append(seq)
        rules[name.strip()] = alternatives
    return rules


def _match(rules, item, text, pos):
    """Yields every end position of ``item`` matched at ``pos``."""
    kind, arg = item
    if kind == "lit":
        if text.startswith(arg, pos):
            yield pos + len(arg)
    elif kind == "cls":
        if pos < len(text) and arg.fullmatch(text[pos]):
            yield pos + 1
    elif kind == "opt":
        yield pos
        yield from _match(rules, arg, text, pos)
    else:
        for seq in rules[arg]:
            yield from _match_seq(rules, seq, text, pos)


def _match_seq(rules, seq, text, pos):
    if not seq:
        yield pos
        return
    for mid in _match(rules, seq[0], text, pos):
        yield from _match_seq(rules, seq[1:], text, mid)


def _accepts(rules, text):
    return len(text) in set(_match(rules, ("ref", "root"), text, 0))


@pytest.fixture(scope="module")
def grammar3():
    return _load_gbnf(gbnf_grammar(G3))


@pytest.mark.parametrize("conf", ["0", "1", "0.5", "0.05", "0.999", "1.0", "1.000"])
def test_grammar_accepts_the_contract(grammar3, conf):
    for region in region_choices(G3):
        for sep in ("", " "):
            text = f'{{"region":{sep}"{region}",{sep}"confidence":{sep}{conf}}}'
            assert _accepts(grammar3, text), text
            parsed = parse_reply(text, G3)
            assert parsed.valid and parsed.region == region


@pytest.mark.parametrize(
    "text",
    [
        '{"region":"middle","confidence":0.5}',
        '{"region":"center","confidence":1.5}',
        '{"region":"center","confidence":-0.1}',
        '{"region":"center","confidence":0.5',
        "center",
        '{"region":"center","confidence":0.1234}',
        '{"confidence":0.5,"region":"center"}',
        '{"region":"center","confidence":NaN}',
        '{"region":"center","confidence":1.01}',
    ],
)
def test_grammar_rejects_everything_else(grammar3, text):
    assert not _accepts(grammar3, text)


@pytest.mark.parametrize(
    "text, region, strict",
    [
        ('{"region": "center", "confidence": 0.9}', "center", True),
        ('{"region": "not_visible", "confidence": 0.2}', NOT_VISIBLE, True),
        ('```json\n{"region": "top-left", "confidence": 0.7}\n```', "top-left", False),
        ('Sure! The bin: {"region": "bottom-right", "confidence": 0.6}.', "bottom-right", False),
        ('{"Region": "Top Left", "Confidence": "0.7"}', "top-left", False),
        ('{"region": "TOP_RIGHT", "confidence": 1}', "top-right", False),
        ('{"region": "middle", "confidence": 0.5}', "center", False),
        ('{"region": "centre", "confidence": 0.5}', "center", False),
        ('{"region": "middle-center", "confidence": 0.5}', "center", False),
        ('{"region": "left-top", "confidence": 0.5}', "top-left", False),
        ('{"region": "upper left corner", "confidence": 0.5}', "top-left", False),
        ('{"region": "center left", "confidence": 0.5}', "middle-left", False),
        ('{"region": "top middle", "confidence": 0.5}', "top-center", False),
        ('{"region": "not visible", "confidence": 0.5}', NOT_VISIBLE, False),
        ('{"region": "none", "confidence": 0.5}', NOT_VISIBLE, False),
        (
            '<think>maybe {"region": "top-left", "confidence": 0.1}</think>'
            '{"region": "center", "confidence": 0.8}',
            "center",
            False,
        ),
        ("region: bottom left, confidence: 0.4", "bottom-left", False),
        ('{"cell": "center", "score": 0.9}', "center", False),
    ],
)
def test_forgiving_fallback(text, region, strict):
    parsed = parse_reply(text, G3)
    assert parsed.valid, parsed
    assert (parsed.region, parsed.strict) == (region, strict)
    expected = -1 if region == NOT_VISIBLE else cell_names(G3).index(region)
    assert parsed.cell == expected and parsed.visible == (expected >= 0)


def test_five_by_five_words_are_not_confused_with_three_by_three_synonyms():
    assert parse_reply('{"region": "upper left", "confidence": 0.5}', G5).region == "upper-left"
    assert parse_reply('{"region": "upper left", "confidence": 0.5}', G3).region == "top-left"
    assert parse_reply('{"region": "leftmost top", "confidence": 0.5}', G5).region == "top-far-left"


@pytest.mark.parametrize(
    "text, reason",
    [
        ('{"region": "center", "confidence": NaN}', "not finite"),
        ('{"region": "center", "confidence": Infinity}', "not finite"),
        ('{"region": "center", "confidence": 1.2}', "outside [0, 1]"),
        ('{"region": "center", "confidence": -0.01}', "outside [0, 1]"),
        ('{"region": "center", "confidence": true}', "not a number"),
        ('{"region": "center", "confidence": "high"}', "not a number"),
        ('{"region": "center"}', "no confidence"),
        ('{"region": "top", "confidence": 0.5}', "not one of"),
        ('{"region": "kitchen", "confidence": 0.5}', "not one of"),
        ('{"region": 3, "confidence": 0.5}', "not a string"),
        ('{"region": null, "confidence": 0.5}', "not a string"),
        ("I see a trash bin.", "no region"),
        ("", "empty"),
        ("x" * (MAX_REPLY_CHARS + 1), "too long"),
    ],
)
def test_invalid_replies_carry_a_reason(text, reason):
    parsed = parse_reply(text, G3)
    assert not parsed.valid and parsed.cell == -1 and parsed.region is None
    assert reason in parsed.reason


def test_non_text_replies_are_invalid():
    for value in (None, 3, b'{"region": "center"}', ["center"]):
        assert not parse_reply(value, G3).valid


@settings(max_examples=400, deadline=None)
@given(st.text(max_size=300))
def test_parser_never_raises_on_random_text(text):
    parsed = parse_reply(text, G3)
    assert isinstance(parsed, ParsedReply)
    assert parsed.valid or parsed.reason != "ok"
    if parsed.valid:
        assert 0.0 <= parsed.confidence <= 1.0 and parsed.region in region_choices(G3)


_JSONISH = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=4)
        | st.dictionaries(
            st.sampled_from(["region", "confidence", "Region", "cell", "x"]) | st.text(max_size=5),
            children,
            max_size=4,
        )
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(_JSONISH, st.text(max_size=20), st.text(max_size=20))
def test_parser_never_raises_on_json_wrapped_in_noise(value, before, after):
    text = before + json.dumps(value) + after
    parsed = parse_reply(text, G3)
    if parsed.valid:
        assert math.isfinite(parsed.confidence) and 0.0 <= parsed.confidence <= 1.0


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(region_choices(G5)), st.floats(0.0, 1.0))
def test_contract_replies_round_trip(region, confidence):
    parsed = parse_reply(json.dumps({"region": region, "confidence": confidence}), G5)
    assert parsed.valid and parsed.strict
    assert parsed.region == region and parsed.confidence == confidence


def test_adversarial_inputs_are_fast():

    for text in [
        "{" * MAX_REPLY_CHARS,
        "[" * MAX_REPLY_CHARS,
        '{"a":"' + "{" * 19_000,
        "region: " * 2_000,
        '{"region":' * 1_500,
    ]:
        t0 = time.perf_counter()
        assert not parse_reply(text, G3).valid
        assert time.perf_counter() - t0 < 0.5


# The key-value pattern the forgiving scan used to be: cubic on long runs of spaces, but on short
# text it is the reference for what the linear scan that replaced it must find.
_OLD_KEY_VALUE = re.compile(
    r"\b(?P<key>[a-z_]+)\b\W{0,3}[:=]\s*\"?(?P<value>[A-Za-z0-9 ._+\-]+?)\"?\s*(?:[,;}\n]|$)",
    re.IGNORECASE,
)
_KV_PIECES = ["a", "c", "region", "confidence", ":", "=", " ", "  ", '"', ",", ";", "}", "\n",
              "\t", "0.9", "!", "-", ".", "_", "x1", "é", "top left"]  # fmt: skip


def test_key_value_scan_finds_what_the_regex_it_replaced_found() -> None:

    rng = random.Random(5)
    differ = 0
    for _ in range(20_000):
        text = "".join(rng.choice(_KV_PIECES) for _ in range(rng.randint(0, 14)))
        old = {m["key"].lower(): m["value"] for m in _OLD_KEY_VALUE.finditer(text)}
        new = _key_values(text)
        # One deliberate difference: a value of spaces alone counts as none (the regex kept a
        # lone space, which no region or confidence can be), so an earlier value of that key stays.
        if new != {k: v for k, v in old.items() if v.strip()}:
            differ += 1
            assert " " in old.values(), (text, old, new)
    assert differ < 20  # the deliberate difference is rare
