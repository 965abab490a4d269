"""benchmarks/scale.py's logic: the linearity fit, the request counters on a real S3 server, the phases of
a point and the read-back of a finished one; the whole benchmark at N=4 on its loopback cluster (slow)."""

from __future__ import annotations

import json
import os

import pytest

from benchmarks import scale, scale_probe
from benchmarks.latency_proxy import LatencyProxy, request_kind
from pipelines.store import storage as storage_lib
from pipelines.store.storage import Storage


def test_fit_tells_linear_from_quadratic_growth():
    ns = [100, 300, 920]
    linear = scale.fit(ns, [5 + 0.2 * n for n in ns])
    assert linear["slope"] == pytest.approx(0.2) and linear["intercept"] == pytest.approx(5)
    assert linear["r2"] == pytest.approx(1.0) and linear["linear"] is True
    quadratic = scale.fit(ns, [0.01 * n * n for n in ns])
    assert quadratic["per_n_ratio"] == pytest.approx(9.2) and quadratic["linear"] is False
    assert scale.fit([100], [1.0])["linear"] is None  # one point: no fit


def test_request_kinds_of_path_style_s3_requests():
    assert request_kind("GET", "/marepo?list-type=2&prefix=runs%2F") == "LIST"
    assert request_kind("GET", "/marepo/runs/a.json") == "GET"
    assert request_kind("HEAD", "/marepo/runs/a.json") == "HEAD"
    assert request_kind("PUT", "/marepo/runs/a.json") == "PUT"
    assert request_kind("POST", "/marepo/runs/big?uploads") == "PUT"
    assert request_kind("POST", "/marepo?delete") == "DELETE"
    assert request_kind("DELETE", "/marepo/runs/a.json") == "DELETE"


def test_driver_hook_and_proxy_count_the_same_requests_by_kind(s3_server, monkeypatch):
    monkeypatch.setattr(storage_lib, "_build_boto_client", storage_lib._build_boto_client)  # restored after
    with LatencyProxy("127.0.0.1", s3_server.port) as proxy:
        monkeypatch.setenv("AWS_ENDPOINT_URL", proxy.url)
        counter = scale_probe.RequestCounter().install()
        store = Storage.from_uri(f"s3://{s3_server.bucket}/scale-counter")
        store.write_bytes("warm.json", b"{}")  # the client's first use (and any probe) before the count
        counter.counts.clear()
        proxy.reset()
        store.write_bytes("a.json", b"{}")
        store.write_bytes("big.bin", os.urandom(2 * 2**20))  # a body sent after "100 Continue"
        assert store.read_bytes("a.json") == b"{}"
        assert store.exists("a.json") and store.list("") == ["a.json", "big.bin", "warm.json"]
        store.delete("a.json")
        expected = {"PUT": 2, "GET": 1, "HEAD": 1, "LIST": 1, "DELETE": 1}
        assert dict(counter.counts) == expected
        assert proxy.snapshot()["kinds"] == expected and proxy.snapshot()["requests"] == 6


def test_a_phase_runs_once_and_a_started_one_counts_as_interrupted(tmp_path):
    state = scale.PointState(tmp_path / "state.json")
    calls = []
    assert state.phase("world", lambda: calls.append(1) or "made") == "made"
    assert scale.PointState(tmp_path / "state.json").phase("world", lambda: calls.append(2)) == "made"
    assert calls == [1]
    state.data["phases"]["first"] = {"status": "started", "interrupted": 0}  # a pass cut off mid-way
    state.save()
    again = scale.PointState(tmp_path / "state.json")
    assert again.phase("first", lambda: "finished by resume") == "finished by resume"
    assert again.interrupted("first") == 1 and again.interrupted("world") == 0
    again.restart()
    assert set(again.data["phases"]) == {"world"} and scale.run_name(4, again.data["restart"]) == "scale-4-r1"


def _point(n: int, resumed: int = 0) -> dict:
    per_unit = {"total": 3.0}
    return {"n": n, "units": 2 * n, "first_pass_resumed": resumed, "first_wall_s": 60.0, "overhead_s_per_unit": 0.1,
            "driver_cpu_s_per_unit": 0.05, "planning_s": 1.0 + n / 100, "all_requests_per_unit": per_unit,
            "driver_requests_per_unit": per_unit, "driver_peak_rss_mb": 500 + (n / 100 if not resumed else 90),
            "rerun_s": 10.0, "rerun_all_requests_per_unit": {"total": 1.0}, "status_s": 2.0, "verify_s": 3.0,
            "rerun_peak_rss_mb": 400, "mlflow_rows_total": 600,
            "stages": {s: {"overhead_s_per_unit": 0.1} for s in scale.STAGES}}


def test_a_resumed_first_pass_is_left_out_of_the_fits_and_targets(tmp_path):
    points = [_point(100), _point(300), _point(920, resumed=1)]
    fitted = scale.fits(points)
    assert fitted["driver peak RSS MB"]["slope"] == pytest.approx(0.01)  # the resumed 920's RSS not in it
    assert fitted["rerun s"]["per_n_ratio"] == pytest.approx(100 / 920)  # flat, fitted over all three points
    checked = {t["target"].split(":")[0]: t for t in scale.targets(points, fitted)}
    assert checked["map"]["value"] == pytest.approx(0.1) and checked["map"]["met"] is True
    assert "(resumed)" in scale.markdown(points, fitted, scale.targets(points, fitted))
    scale.plot(points, tmp_path / "scale.png")
    assert (tmp_path / "scale.png").read_bytes()[:4] == b"\x89PNG"


def test_a_finished_point_is_read_back_without_starting_anything(tmp_path):
    folder = tmp_path / "n4"
    folder.mkdir()
    (folder / "point.json").write_text(json.dumps({"n": 4, "measured": "before"}))
    assert scale.measure_point(4, tmp_path, cpus=1) == {"n": 4, "measured": "before"}
    assert sorted(p.name for p in folder.iterdir()) == ["point.json"]  # no world, no services, no state


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_benchmark_at_four_units_on_its_loopback_cluster(tmp_path):
    point = scale.measure_point(4, tmp_path, cpus=1)
    assert point["units"] == 8 and point["first_pass_resumed"] == 0
    assert {s: v["units"] for s, v in point["stages"].items()} == {"map": 4, "generate": 4}
    assert point["unit_compute_s"] > 0 and point["planning_s"] > 0 and point["driver_peak_rss_mb"] > 100
    driver, every = point["driver_requests_per_unit"], point["all_requests_per_unit"]
    assert every["total"] > driver["total"] > 0 and every["PUT"] >= driver["PUT"] > 0  # workers' writes too
    assert point["mlflow_rows"]["runs"] == 3 and point["mlflow_rows_total"] > 0  # pipeline, map, generate
    assert 0 < point["rerun_all_requests_per_unit"]["total"] < every["total"]
    state = json.loads((tmp_path / "n4" / "state.json").read_text())
    assert state["phases"]["rerun"]["result"]["stages"]["map"]["skipped"] is True
    assert scale.measure_point(4, tmp_path, cpus=1) == json.loads((tmp_path / "n4" / "point.json").read_text())
