"""The grounding prompt, its output contract, the JSON schema and the GBNF grammar.

The grid is described only in words; it is never drawn onto the image (paper, section III-A). The
model must answer with one JSON object ``{"region": <cell name> | "not_visible", "confidence":
0..1}``. The same contract is offered three ways for constrained decoding, because each server
speaks a different dialect: a JSON schema (llama.cpp ``response_format``/``json_schema``, vLLM
structured outputs, Ollama ``format``) and a GBNF grammar (llama.cpp ``grammar``).
"""

from __future__ import annotations

from jaxfly.grounding.grid import NOT_VISIBLE, GridSpec, cell_names, col_words, row_words

MAX_INSTRUCTION_CHARS = 500


def validate_instruction(instruction: str) -> str:
    """Returns the stripped instruction, or raises ValueError if it is empty or too long."""
    text = " ".join(str(instruction).split())
    if not text:
        raise ValueError("the instruction is empty; say what to fly to, e.g. 'go to the trash bin'")
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise ValueError(
            f"the instruction has {len(text)} characters; keep it under {MAX_INSTRUCTION_CHARS}"
        )
    return text


def _grid_description(grid: GridSpec) -> str:
    if grid.n_cells == 1:
        return "Treat the whole image as a single region named center."
    return (
        f"Imagine the image divided into a {grid.rows} x {grid.cols} grid of equal cells. The grid "
        "is not drawn on the image. "
        f"Rows from top to bottom: {', '.join(row_words(grid))}. "
        f"Columns from left to right: {', '.join(col_words(grid))}. "
        f"The cells are named: {', '.join(cell_names(grid))}."
    )


def build_prompt(instruction: str, grid: GridSpec) -> str:
    """The text part of the grounding query for ``instruction`` on ``grid``.

    Args:
        instruction: the operator's instruction, e.g. "go to the trash bin".
        grid: the grid the answer refers to (only its rows and columns matter here).

    Returns:
        The prompt, which states the grid in words and the output contract.
    """
    text = validate_instruction(instruction)
    # No worked example with a concrete cell: a small model tends to copy it verbatim.
    return (
        "You are the perception module of a flying robot looking through its forward camera. "
        f"{_grid_description(grid)}\n"
        f'Instruction: "{text}"\n'
        "Find the object that the instruction refers to and answer with the region that contains "
        f"it. If it is not in the image, answer {NOT_VISIBLE}. Reply with one JSON object and "
        'nothing else: {"region": "<one region name, or ' + NOT_VISIBLE + '>", "confidence": '
        "<a number from 0 to 1: how sure you are>}."
    )


def region_choices(grid: GridSpec) -> tuple[str, ...]:
    """Every allowed value of ``region``: the cell names, then ``not_visible``."""
    return (*cell_names(grid), NOT_VISIBLE)


def response_schema(grid: GridSpec) -> dict:
    """JSON schema of the output contract (for ``response_format`` and Ollama's ``format``)."""
    return {
        "type": "object",
        "properties": {
            "region": {"type": "string", "enum": list(region_choices(grid))},
            "confidence": {"type": "number", "minimum": 0, "maximum": 1},
        },
        "required": ["region", "confidence"],
        "additionalProperties": False,
    }


def gbnf_grammar(grid: GridSpec) -> str:
    """GBNF grammar (llama.cpp) that admits exactly the compact contract objects.

    The confidence is ``0``, ``1``, ``0.d``, ``0.dd``, ``0.ddd`` or ``1.0``/``1.00``/``1.000``, so a
    constrained model cannot produce a value outside [0, 1]. Only the rules' alternatives and
    ``?`` are used, which every llama.cpp grammar version understands.
    """
    regions = " | ".join(f'"\\"{name}\\""' for name in region_choices(grid))
    return "\n".join(
        [
            'root ::= "{" ws "\\"region\\"" ws ":" ws region ws "," ws "\\"confidence\\"" ws ":" '
            'ws conf ws "}"',
            f"region ::= {regions}",
            'conf ::= "0" frac? | "1" one?',
            'frac ::= "." [0-9] [0-9]? [0-9]?',
            'one ::= "." "0" "0"? "0"?',
            'ws ::= " "?',
        ]
    )
