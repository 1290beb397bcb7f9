"""`plcsafe bench planner` runs, checks the naive reference agrees, and keeps the JSON names tooling reads."""

from __future__ import annotations

import json

from lab.bench import planner as bench


def test_bench_json_keeps_its_names_and_the_naive_reference_agrees(capsys):
    assert bench.main(["--n", "60", "--naive-n", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("p50_ms", "p99_ms", "naive_p50_ms", "speedup", "columns", "robots"):
        assert key in result
    assert result["columns"] == 512 and result["robots"] == 2
    assert result["naive_owners_agree"] and result["naive_max_abs_diff_m"] <= 1e-6
    assert result["naive_n"] >= 1 and result["p50_ms"] > 0 and result["speedup"] > 0
    assert result["probe"]["iterations"] == 3_000_000 and result["probe"]["loop_3m_s"] > 0
