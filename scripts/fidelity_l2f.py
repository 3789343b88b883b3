"""RAPTOR in jaxfly vs RAPTOR in foundation-policy + l2f on 4096 airframes (the fidelity check).

Usage (from the repository root):

    python scripts/fidelity_l2f.py [--airframes 4096] [--seed 0] [--out out/fidelity.json]

Exits 1 if the success rates differ by more than one percentage point.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    """Runs the comparison, prints and writes the result."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--airframes", type=int, default=4096)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--out", type=Path, default=Path("out/fidelity_l2f.json"))
    args = parser.parse_args()

    # Run from a checkout without installing jaxfly: the repository root holds the package.
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from jaxfly.bench.fidelity import compare

    result = compare(args.airframes, seed=args.seed, checkpoint=args.checkpoint)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for key, value in result.items():
        print(f"{key:32s} {value}")
    print(f"wrote {args.out}")
    return 0 if result["success_rate_difference_pp"] <= 1.0 else 1


if __name__ == "__main__":
    sys.exit(main())
