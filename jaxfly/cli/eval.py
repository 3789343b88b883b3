"""``jaxfly eval paper``: the paper's tables regenerated in simulation, beside its numbers.

    jaxfly eval paper --episodes 15 --out out/eval
    jaxfly eval paper --tables I,IV --grounder openai --url http://127.0.0.1:8080/v1

writes ``tables.md``, ``tables.json`` and the figures into ``--out`` (docs/eval.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``jaxfly eval`` and its ``paper`` experiment."""
    p = subparsers.add_parser("eval", help="regenerate the paper's experiments in simulation")
    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    sub.required = True
    q = sub.add_parser(
        "paper",
        help="Tables I-V, failure attribution and figures (tables.md, tables.json)",
        description=__doc__.splitlines()[0],
    )
    q.add_argument("--tables", default="I,II,III,IV,V", help="comma-separated (I,II,III,IV,V)")
    q.add_argument("--episodes", type=int, default=15, help="flights per referent and set (15)")
    q.add_argument("--grounder", default="oracle", help="oracle, openai or ollama")
    q.add_argument("--url", default=None, help="the VLM server of openai/ollama")
    q.add_argument("--airframe", default="crazyflie", help="a jaxfly.dynamics preset")
    q.add_argument("--seed", type=int, default=0, help="first layout seed")
    q.add_argument("--duration", type=float, default=30.0, help="timeout of a flight [s]")
    q.add_argument("--no-figures", action="store_true", help="skip the Fig. 4/5 flights")
    q.add_argument("--no-stages", action="store_true", help="skip the per-stage compute table")
    q.add_argument("--out", type=Path, default=Path("out/eval"), help="output folder")
    q.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``jaxfly eval paper``."""
    from jaxfly.eval import run as runner
    from jaxfly.eval import writer
    from jaxfly.eval.flights import EvalConfig

    tables = tuple(t.strip().upper() for t in args.tables.split(",") if t.strip())
    cfg = EvalConfig(
        tables=tables,
        episodes=args.episodes,
        airframe=args.airframe,
        seed=args.seed,
        duration_s=args.duration,
        figures=not args.no_figures,
        stages=not args.no_stages,
    )
    report = runner.evaluate(cfg, args.out, args.grounder, args.url)
    md, js = writer.write(report, args.out)
    print(f"wrote {md}, {js} and {len(report['figures'])} figures")
    return 0
