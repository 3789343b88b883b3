"""``jaxfly bench onboard`` runs end to end and reports what it promises (not a timing test)."""

import json
from pathlib import Path

from jaxfly.cli import main


def test_bench_onboard_report_structure(tmp_path: Path) -> None:
    out = tmp_path / "onboard.json"
    argv = ["bench", "onboard", "--duration", "0.25", "--no-vehicle", "--planner-hz", "0",
            "--grounding-hz", "0", "--load-in", "thread", "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    report = json.loads(out.read_text())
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


def test_bench_onboard_rejects_bad_rates() -> None:
    assert main(["bench", "onboard", "--rate", "250", "--no-vehicle"]) == 2
