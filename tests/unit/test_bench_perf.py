import json
import math

from uwbquad.bench import perf


def _results(filters: perf.StepTimes | None) -> perf.PerfResults:
    return perf.PerfResults(
        sim=perf.SimSpeed(60.0, 3, 0.3, 0.4), paper=perf.PaperTiming(30, 2, 120, 31.0, 28.0, 0.45, default=True),
        chain=perf.ChainLatency(perf.Latency(3000.0, 6000.0, 600), perf.Latency(500.0, 2500.0, 3000), 30.0),
        multilateration_us=20.0, filters=filters, filters_note="" if filters else "filterpy not installed",
        load_before=0.5, load_after=0.7, cores=2)


def test_the_report_gives_each_end_to_end_figure_against_its_goal() -> None:
    text = perf.report(_results(perf.StepTimes(20.0, 18.0, 18.5, 40.0)))
    assert "200 simulated s per wall s (goal >= 150: met)" in text
    assert "150 per CPU s" in text
    assert "31.0 s wall for the command (goal <= 30: NOT met)" in text
    assert "chain p99 / hop p99 = 2.4 (goal <= 3: met)" in text
    assert "MCC-KF / filterpy = 0.50" in text


def test_without_filterpy_the_filter_line_says_why_it_is_skipped() -> None:
    text = perf.report(_results(None))
    assert "filter step: filterpy not installed" in text and "filterpy KF" not in text


def test_the_json_form_holds_every_figure_and_the_derived_ratios() -> None:
    doc = json.loads(json.dumps(perf.perf_json(_results(None))))
    assert doc["sim"]["wall_s"] == 0.3 and doc["paper"]["flights"] == 120 and doc["filters"] is None
    assert math.isclose(doc["derived"]["chain_p99_vs_hop_p99"], 2.4)


def test_latency_percentiles_are_in_microseconds_and_empty_samples_are_nan() -> None:
    lat = perf.Latency.of([0.001] * 99 + [0.010])
    assert lat.median_us == 1000.0 and lat.n == 100 and 1000.0 < lat.p99_us <= 10000.0
    assert math.isnan(perf.Latency.of([]).p99_us)
