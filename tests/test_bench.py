"""``emgps bench``'s bookkeeping: the timing helper, the growth exponents, the outputs, the CLI's checks.

The measurements themselves are timings (not asserted); what is tested is what turns them into
the table and the plot.
"""

import json
from types import SimpleNamespace

import pytest

from emgps_casadi.bench import markdown, write_results
from emgps_casadi.bench.report import growth
from emgps_casadi.bench.timing import fmt_seconds, measure
from emgps_casadi.cli import main


def synthetic(a=2.0, b=1.0):
    rows = [{"K": K, "N": 10} for K in (30, 100, 300)] + [{"K": 30, "N": N} for N in (50, 200)]
    for r in rows:
        for stage in ("estep", "mstep", "fit", "newton_hessian"):
            r[stage] = 1e-3 * (r["K"] / 30) ** a * (r["N"] / 10) ** b
    return rows


def test_growth_recovers_the_exponents_of_a_power_law():
    rows = synthetic(2.0, 1.0)
    assert growth(rows, "K", "fit") == pytest.approx(2.0)
    assert growth(rows, "N", "fit") == pytest.approx(1.0)


def test_measure_times_repeated_calls_and_returns_the_last_result(monkeypatch):
    """On a fake clock each call advances by a set amount, so the bookkeeping is exact."""
    from emgps_casadi.bench import timing

    clock = {"now": 0.0, "calls": 0}
    # warm-up 1 call, calls per sample 1, 4, 16 (16 × 2 ms ≥ 10 ms), then two more samples of 16
    cost = [0.002] * (1 + 1 + 4 + 16) + [0.005] * 16 + [0.001] * 16

    def fn():
        clock["now"] += cost[clock["calls"]]
        clock["calls"] += 1
        return clock["calls"]

    monkeypatch.setattr(timing, "time", SimpleNamespace(perf_counter=lambda: clock["now"]))
    seconds, samples, calls, out = measure(fn, repeat=3, min_time=0.01)
    assert (samples, calls, out) == (3, 16, len(cost)) and clock["calls"] == len(cost)
    assert seconds == pytest.approx(0.002, rel=1e-9)  # the median of 2, 5 and 1 ms per call
    assert measure(lambda: 7, repeat=1, min_time=0.0, warmup=False)[1:] == (1, 1, 7)
    assert fmt_seconds(0.5e-3) == "500 µs" and fmt_seconds(2.5) == "2.5 s" and fmt_seconds(float("nan")) == "–"


def test_results_are_written_as_json_markdown_and_a_plot(tmp_path):
    fig = {"key": "em.iteration_newton", "label": "one EM iteration", "seconds": 0.25, "repeats": 3, "calls": 1,
           "detail": "estep 5 ms"}
    results = {"quick": True, "machine": {"cpus": 2, "machine": "x86_64", "python": "3.11", "versions": {"casadi": "3"}},
               "sections": {"em": [fig]}, "scaling": synthetic(), "seconds": 12.0}
    paths = write_results(results, tmp_path / "b.json")
    assert json.loads(paths["json"].read_text()) == results
    md = paths["markdown"].read_text()
    assert "| one EM iteration | 250 ms | 3×1 | ≤ 30 ms | estep 5 ms |" in md
    assert "fit ∝ K^2.00 N^1.00" in md and md == markdown(results)
    assert paths["plot"].stat().st_size > 0


@pytest.mark.parametrize("out, message", [("bench.txt", "must name a .json file"), (".", "is not a file")])
def test_bench_refuses_a_bad_out_in_one_line(capsys, out, message):
    assert main(["bench", "--out", out]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
