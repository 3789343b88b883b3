"""``jaxfly fly``: one VLN episode in simulation, with its record and the paper's figures.

    jaxfly fly --scene lab --instruction "go to the trash bin" --grounder oracle --out out/fly

writes ``episode.json`` (the metrics, the failure label and the stage records), ``trajectory.png``
(planned against flown with take-off, goal, referent and obstacles, top and side: the paper's
Fig. 5) and ``frame.png`` (a grounding frame with the grid, the chosen cell and the projected goal:
the paper's Fig. 4).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``jaxfly fly``."""
    p = subparsers.add_parser(
        "fly", help="fly one VLN episode in simulation (episode.json, figures)"
    )
    p.add_argument("--scene", default="lab", help="lab, lab_clutter or forest")
    p.add_argument("--instruction", default="go to the trash bin")
    p.add_argument("--airframe", default="crazyflie", help="a jaxfly.dynamics preset")
    p.add_argument("--grounder", default="oracle", help="oracle, openai or ollama")
    p.add_argument("--url", default=None, help="the VLM server of openai/ollama")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=30.0, help="timeout [s]")
    p.add_argument("--out", default="out/fly", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``jaxfly fly``."""
    from jaxfly.jsonsafe import json_ready
    from jaxfly.sim import fly_figures
    from jaxfly.sim.episode import EpisodeConfig, run_episode

    cfg = EpisodeConfig(
        scene=args.scene,
        instruction=args.instruction,
        grounder=args.grounder,
        url=args.url,
        airframe=args.airframe,
        seed=args.seed,
        duration_s=args.duration,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    episode = run_episode(cfg)
    record = {
        **episode["metrics"],
        "config": dataclasses.asdict(cfg),
        "records": episode["records"],
    }
    # JSON has no NaN or infinity: such values are written as null.
    (out / "episode.json").write_text(
        json.dumps(json_ready(record), indent=2, default=float) + "\n"
    )
    fly_figures.trajectory_png(episode, out / "trajectory.png")
    fly_figures.frame_png(episode, out / "frame.png")
    m = episode["metrics"]
    print(
        json.dumps(
            {k: m[k] for k in ("success", "goal_error_m", "tracking_error_mean_m", "failure")},
            default=float,
        )
    )
    print(f"wrote {out / 'episode.json'}, {out / 'trajectory.png'}, {out / 'frame.png'}")
    return 0
