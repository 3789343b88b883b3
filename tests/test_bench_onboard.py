"""``jaxfly bench onboard`` runs end to end and reports what it promises (not a timing test)."""

import json
from pathlib import Path

from jaxfly.cli import main


def _bench(
    tmp_path: Path, duration: float, planner_hz: int, grounding_hz: int, load_in: str
) -> dict:
    """``jaxfly bench onboard`` without a vehicle; returns its JSON report."""
    out = tmp_path / "onboard.json"
    argv = ["bench", "onboard", "--duration", str(duration), "--no-vehicle", "--planner-hz",
            str(planner_hz), "--grounding-hz", str(grounding_hz), "--load-in", load_in,
            "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    return json.loads(out.read_text())


def test_bench_onboard_report_structure(tmp_path: Path) -> None:
    report = _bench(tmp_path, 0.25, planner_hz=0, grounding_hz=0, load_in="thread")
    assert report["rate_hz"] == 400 and report["policy"] == "raptor"
    for phase in ("idle", "loaded"):
        r = report["phases"][phase]
        assert r["ticks"] == 100  # 0.25 s at 400 Hz, every tick accounted for
        assert 0 <= r["deadline_misses"] <= r["ticks"]
        assert 0 < r["policy_us"]["p50"] <= r["policy_us"]["p99"] <= r["policy_us"]["max"]
        for reference in ("policy_hot_us", "floor_us"):  # measured in the same ticks
            assert 0 < r[reference]["p50"] <= r[reference]["p99"]
    assert report["policy_p99_loaded_over_idle"] > 0
    assert report["policy_p99_over_floor_p99"] > 0
    # In-process (JAX already started by other tests) the setting can't apply; it says so.
    assert isinstance(report["synchronous_dispatch"], bool)


def test_bench_onboard_loads_plan_and_ground_in_a_child_process(tmp_path: Path) -> None:
    # The default load: the jitted EGO-Planner and the grounding pipeline, in a spawned process.
    report = _bench(tmp_path, 0.5, planner_hz=10, grounding_hz=2, load_in="process")
    assert report["load_in"] == "process" and "loads" not in report["phases"]["idle"]
    loads = report["phases"]["loaded"]["loads"]
    assert set(loads) == {"planner", "grounding"}
    for task in loads.values():
        assert task["runs"] >= 1 and 0 <= task["overruns"] <= task["runs"]
        assert 0 < task["latency_ms_p50"] <= task["latency_ms_p99"] < 60_000


def test_bench_onboard_rejects_bad_rates() -> None:
    assert main(["bench", "onboard", "--rate", "250", "--no-vehicle"]) == 2
