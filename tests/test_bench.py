"""The benchmarks run (quick variants) and give sane numbers; their figures are not asserted
(timing on a shared machine is not a test)."""

from __future__ import annotations

import json

from aapf_service.bench.__main__ import cli


def test_quick_tick_benchmark_completes_with_sane_numbers(tmp_path, capsys):
    assert cli(["printer_ticks", "--quick", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "printer_ticks.json").read_text())
    assert result["ticks"] == 1000
    assert 0.0 < result["p50_ms"] <= result["p99_ms"] <= result["max_ms"] < 10_000.0
    assert result["outcomes"] and set(result["outcomes"]) <= {"converged", "stalled"}
    assert result["machine"]["cpus"] >= 1
    assert "printer_ticks" in capsys.readouterr().out


def test_unknown_benchmark_is_an_error(tmp_path, capsys):
    import pytest

    with pytest.raises(SystemExit):
        cli(["nonsense", "--out", str(tmp_path)])
    assert "unknown benchmark" in capsys.readouterr().err


def test_a_scenario_whose_goal_is_refused_is_a_rejected_row_with_the_reason():
    """The printer goal 5 cm higher: its wrist's spheres overlap the printer's at the goal pose
    (the sphere models' conservatism, docs/scenarios.md), so the planner refuses it at once; the
    row says so, with the reason, instead of an idle run to the time limit."""
    from aapf_service.bench.scenarios import family, run_one
    from aapf_service.config import ServiceConfig

    goals = dict((goal.id, goal) for scene, goal in family() if goal is not None)
    row = run_one("printer", goals["printer_+0.05m_+0.00rad"], ServiceConfig())
    assert row["outcome"] == "rejected" and row["time_s"] == 0.0
    assert "goal pose" in str(row["message"]) and "wrist_3" in str(row["message"])


def test_the_benchmark_sources_send_the_same_spheres_in_either_layout():
    """A frame of the input-load sources, as columns and as maps: the same spheres, moved by
    the same noise (the two layouts' rows measure the same load)."""
    import numpy as np

    from aapf_service.bench.scenes import surface_cloud
    from aapf_service.bench.sources import encode_frame
    from aapf_service.protocol import SphereColumns, decode_obstacles

    cloud = surface_cloud(64, seed=3)
    noise = np.random.default_rng(0).normal(0.0, 0.002, (64, 3))
    frames = [
        decode_obstacles("t", encode_frame(layout, cloud, SphereColumns.of(cloud), noise, 2.0))
        for layout in ("columns", "maps")
    ]
    assert frames[0] == frames[1]
    moved = np.array([s.center for s in frames[0].spheres])
    np.testing.assert_allclose(moved - np.array([s.center for s in cloud]), noise, atol=1e-12)
