"""``benchmarks/accuracy.py`` at smoke scale: one tiny held-out scene in a hand-built run folder (a
random-weight encoder, a briefly mapped ``orig`` head and an untrained regressor stand in for a
pipeline run; no Ray). Checks the report and tables, the constant-pose baseline against an
independent computation, and one quality relation that holds at this scale: the mean mapping pose
is far closer in rotation than an untrained regressor. (ACE + RANSAC vs the constant pose needs a
converged head: minutes of mapping with the pretrained encoder, beyond this test's budget; the
benchmark run itself reports it.)"""

import argparse
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eval_helpers import SCENE, tiny_eval_run
from marepo.geometry import mean_pose_c2w, rotation_angle_deg
from pipelines.stages import analysis
from pipelines.stages.map_stage import report_key
from pipelines.store.storage import Storage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import accuracy  # noqa: E402


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    cfg, scene, run_storage = tiny_eval_run(tmp_path_factory.mktemp("accworld"), "acc",
                                            {"regressor": {"optim": {"batch_size": 4}},
                                             "evaluate": {"all_frames": True}})  # as the synth presets
    run_storage.write_json(report_key(SCENE, "orig"), {"train_s": 12.5})
    report = accuracy.run_accuracy(cfg, run_storage, per_scene_epochs=2, noise_fractions=(0.0, 0.5, 1.0))
    return cfg, scene, run_storage, report


def _noise_rows(report):
    return [row for table in report["noise"] for row in table["rows"]]


def test_report_and_tables_have_every_method_and_noise_level(bench):
    cfg, scene, run_storage, report = bench
    assert report["scenes"] == [SCENE] and report["per_scene_epochs"] == 2
    # No finetune stage ran in this folder: marepo_S is absent, every other method present.
    assert list(report["methods"]) == ["ace", "marepo", "per_scene", "constant"]
    n_query = len(scene.scans[1].frames)
    for method, result in report["methods"].items():
        (entry,) = result["scenes"]
        assert entry["n_frames"] == n_query
        assert result["average"]["median_t_m"] == entry["median_t_m"]
        assert set(accuracy.TABLE_THRESHOLDS) <= set(entry["pct"])
    assert report["methods"]["ace"]["average"]["mapping_s"] == 12.5
    assert report["methods"]["per_scene"]["average"]["mapping_s"] > 12.5  # head + its own training
    assert report["methods"]["constant"]["average"]["fps"] is None
    assert report["methods"]["marepo"]["average"]["fps"] > 0
    assert run_storage.exists(accuracy.per_scene_key(SCENE, 2))
    assert [t["half_width_m"] for t in report["noise"]] == list(accuracy.NOISE_HALF_WIDTHS_M)
    assert [[row["fraction"] for row in t["rows"]] for t in report["noise"]] == [[0.0, 0.5, 1.0]] * 2

    table = accuracy.markdown(report)
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    for method, result in report["methods"].items():
        assert f"| {accuracy.METHODS[method]} | {accuracy._cm_deg(result['scenes'][0])} |" in table
    assert "| 50% |" in table and "| 100% |" in table
    assert "±10 cm" in table and "±50 cm" in table
    query = report["query_coordinates"]
    assert f"| {SCENE} | {query['scenes'][0]['cells']} | {query['scenes'][0]['median_m'] * 100:.1f} |" in table
    within = query["average"]["within"]
    assert list(within) == ["0.1", "0.5"] and 0.0 <= within["0.1"] <= within["0.5"] <= 1.0
    # header rows: 2 method tables, 2 noise tables, the heads' coordinate table (+ its Avg. row)
    assert len(rows) == 5 + 2 * len(report["methods"]) + len(_noise_rows(report)) + 2


def test_constant_pose_matches_its_definition_and_beats_an_untrained_regressor(bench):
    _, scene, _, report = bench
    avg = {m: r["average"] for m, r in report["methods"].items()}
    mean_c2w = mean_pose_c2w(np.stack([f.pose_c2w_44 for f in scene.scans[0].frames]))
    assert np.allclose(mean_c2w[:3, :3] @ mean_c2w[:3, :3].T, np.eye(3)) and np.linalg.det(mean_c2w[:3, :3]) > 0
    truth = np.stack([f.pose_c2w_44 for f in scene.scans[1].frames])
    t_err = np.linalg.norm(truth[:, :3, 3] - mean_c2w[:3, 3], axis=1)
    r_err = rotation_angle_deg(np.broadcast_to(mean_c2w[:3, :3], truth[:, :3, :3].shape), truth[:, :3, :3])
    assert avg["constant"]["median_t_m"] == pytest.approx(float(np.median(t_err)), rel=1e-9)
    assert avg["constant"]["median_r_deg"] == pytest.approx(float(np.median(r_err)), rel=1e-9)
    # Measured: constant pose ~20 deg (the scans look the same way on average), untrained ~130 deg.
    assert avg["constant"]["median_r_deg"] < 0.5 * avg["marepo"]["median_r_deg"]
    for table in report["noise"]:
        noise = table["rows"]
        assert noise[0]["average"]["median_t_m"] == pytest.approx(avg["marepo"]["median_t_m"], abs=1e-9)
        assert noise[-1]["average"]["median_t_m"] != noise[0]["average"]["median_t_m"]


def test_noise_touches_the_requested_fraction():
    sc_b3hw = torch.zeros(2, 3, 40, 50)
    noisy = accuracy.UniformNoise(0.4, 0.1, seed=3)(sc_b3hw)
    moved = (noisy != 0).any(dim=1)
    assert abs(moved.float().mean().item() - 0.4) < 0.03
    assert noisy.abs().max().item() <= 0.1
    again = accuracy.UniformNoise(0.4, 0.1, seed=3)(sc_b3hw)
    assert torch.equal(noisy, again)
    with pytest.raises(ValueError, match="fraction"):
        accuracy.UniformNoise(1.5, 0.1, seed=0)


def test_true_coordinates_mode_solves_ransac_exactly_and_trains_per_scene_from_depth(bench):
    cfg, scene, run_storage, _ = bench
    # Its own run folder, as the benchmark's ``<run.name>-depth``, holding only the regressor.
    depth_storage = Storage.from_uri(cfg.run.storage).child(f"{cfg.run.name}-depth")
    key = accuracy.evaluate.regressor_key(cfg.train.name)
    depth_storage.write_bytes(key, run_storage.read_bytes(key))
    report = accuracy.run_accuracy(cfg, depth_storage, per_scene_epochs=2, noise_fractions=(0.0, 1.0),
                                   coordinates="depth")
    assert report["coordinates"] == "depth"
    assert list(report["methods"]) == ["ace", "marepo", "per_scene", "constant"]
    ace = report["methods"]["ace"]["average"]
    # True coordinates lie on the cells' rays: RANSAC recovers the query poses to numerical precision
    # (a head's coordinates in the same run are metres off).
    assert ace["median_t_m"] < 1e-3 and ace["median_r_deg"] < 0.01 and ace["pct"]["5cm5deg"] == 100.0
    assert ace["mapping_s"] is None  # no head was mapped
    assert report["methods"]["per_scene"]["average"]["mapping_s"] > 0
    # The per-scene model of this mode learned from depth shards of the mapping scan (sky masked).
    assert depth_storage.exists(accuracy.per_scene_key(SCENE, 2))
    manifest = depth_storage.child(f"finetune/{SCENE}/data").read_parquet("manifest.parquet")
    assert sum(manifest.column("rows").to_pylist()) == len(scene.scans[0].frames) * (1 + cfg.generate.variants)
    marepo_noise = [row["average"]["median_t_m"] for row in report["noise"][0]["rows"]]
    assert marepo_noise[0] == pytest.approx(report["methods"]["marepo"]["average"]["median_t_m"], abs=1e-9)
    assert report["query_coordinates"] is None  # no head here: nothing to compare with the truth


def test_coordinate_quality_is_one_on_true_coordinates_and_low_on_a_weak_head(bench):
    cfg, _, run_storage, report = bench
    assert report["training_data"] is None  # this folder has no generate manifest
    threshold, subsample = cfg.ransac.threshold_px, cfg.ransac.subsample
    depth_data, depth_manifest = accuracy.depth_mapping_correspondences(cfg, run_storage.child("quality"), SCENE)
    truth = analysis.coordinate_quality(depth_data, depth_data.read_parquet("manifest.parquet"), threshold, subsample,
                                        accuracy.scan_centres(cfg))
    # True coordinates lie on their cells' rays: every valid cell of every sample, variants included.
    assert truth["p10"] == 1.0 and truth["originals_median"] == 1.0
    assert truth["samples"] == depth_manifest.n_frames * (1 + cfg.generate.variants)
    # These samples are the mapping scan's own frames: each is 0 m from a mapping camera (the shard
    # poses are mean-relative, so a centre not moved back to the world frame would land metres away).
    assert truth["by_view_distance"] == [{"from_m": 0.0, "to_m": analysis.VIEW_DISTANCE_EDGES_M[0],
                                          "samples": truth["samples"], "median": 1.0}]
    head_data = run_storage.child(f"finetune/{SCENE}/data")  # the per-scene model's data: the head's coordinates
    head = analysis.coordinate_quality(head_data, head_data.read_parquet("manifest.parquet"), threshold, subsample)
    assert head["samples"] == truth["samples"] and head["median"] < 0.5
    assert "by_view_distance" not in head
    text = accuracy.markdown({**report, "training_data": head})
    assert f"median {head['median'] * 100:.1f} % of valid cells within 10 px" in text
    bins = [{"from_m": 0.0, "to_m": 0.5, "samples": 3, "median": 0.25},
            {"from_m": 2.0, "to_m": None, "samples": 1, "median": 0.0}]
    text = accuracy.markdown({**report, "training_data": {**head, "by_view_distance": bins}})
    assert "| 0-0.5 m | 3 | 25.0 % |" in text and "| >= 2 m | 1 | 0.0 % |" in text


def test_a_true_coordinate_regressor_row_uses_the_heads_coordinates(bench):
    cfg, _, run_storage, report = bench
    # The run's own regressor stands in for one trained on true coordinates: given the same heads'
    # coordinates it must reproduce the marepo row exactly, under its own name.
    model = accuracy.load_marepo_regressor(accuracy._load(run_storage, accuracy.evaluate.regressor_key(cfg.train.name)))
    again = accuracy.run_accuracy(cfg, run_storage, per_scene_epochs=2, noise_fractions=(0.0,), true_regressor=model)
    assert list(again["methods"]) == ["ace", "marepo", "per_scene", "marepo_true", "constant"]
    true_row, marepo_row = again["methods"]["marepo_true"]["average"], report["methods"]["marepo"]["average"]
    assert (true_row["median_t_m"], true_row["median_r_deg"]) == (marepo_row["median_t_m"], marepo_row["median_r_deg"])
    assert true_row["mapping_s"] == 12.5  # the head's mapping only
    assert f"| {accuracy.METHODS['marepo_true']} |" in accuracy.markdown(again)
    with pytest.raises(ValueError, match="true_regressor"):
        accuracy.run_accuracy(cfg, run_storage, coordinates="depth", true_regressor=model)


def test_query_coordinate_error_is_zero_on_the_truth_and_the_shift_of_a_shifted_truth(bench):
    cfg, scene, _, _ = bench
    frames = scene.scans[1].frames[:3]
    truth = accuracy.evaluate.depth_coordinates(cfg, torch.device("cpu"))
    exact = analysis.query_coordinate_error(cfg, truth, frames, torch.device("cpu"))
    assert exact["cells"] > 0 and exact["median_m"] == 0.0 and exact["within"] == {"0.1": 1.0, "0.5": 1.0}

    def shifted(frames):  # every cell 0.3 m off along x: outside 10 cm, inside 50 cm
        sc_b3hw, K_b33, mask_b1hw = truth(frames)
        return sc_b3hw + torch.tensor([0.3, 0.0, 0.0]).reshape(1, 3, 1, 1), K_b33, mask_b1hw

    off = analysis.query_coordinate_error(cfg, shifted, frames, torch.device("cpu"))
    assert off["cells"] == exact["cells"] and off["median_m"] == pytest.approx(0.3, abs=1e-5)
    assert off["within"] == {"0.1": 0.0, "0.5": 1.0}
    assert exact["within_px"] == 1.0 and exact["within_px_depth_error_m"] == pytest.approx(0.0, abs=1e-5)

    centres_b311 = torch.tensor(np.stack([f.pose_c2w_44[:3, 3] for f in frames]), dtype=torch.float32)[..., None, None]

    def deeper(frames):  # every point half as far again along its own ray: reprojects exactly, depth 1.5x
        sc_b3hw, K_b33, mask_b1hw = truth(frames)
        return centres_b311 + 1.5 * (sc_b3hw - centres_b311), K_b33, mask_b1hw

    along = analysis.query_coordinate_error(cfg, deeper, frames, torch.device("cpu"))
    assert along["within_px"] == 1.0 and along["within"]["0.1"] < 0.05
    true_sc, _, valid = truth(frames)
    z_true = np.stack([(np.linalg.inv(f.pose_c2w_44) @ np.vstack([x.reshape(3, -1), np.ones((1, x[0].size))]))[2]
                       for f, x in zip(frames, true_sc.double().numpy())])[valid[:, 0].reshape(len(frames), -1).numpy()]
    assert along["within_px_depth_error_m"] == pytest.approx(0.5 * float(np.median(z_true)), rel=1e-3)


def test_binned_medians_puts_each_value_in_its_half_open_bin():
    x_n = np.array([0.0, 0.49, 0.5, 1.5, 7.0, 2.0])
    y_n = np.array([1.0, 0.0, 0.3, 0.5, 0.2, 0.4])
    bins = analysis._binned_medians(x_n, y_n, (0.5, 1.0, 2.0))
    assert [(b["from_m"], b["to_m"], b["samples"], b["median"]) for b in bins] == [
        (0.0, 0.5, 2, 0.5), (0.5, 1.0, 1, 0.3), (1.0, 2.0, 1, 0.5), (2.0, None, 2, pytest.approx(0.3))]


def test_rerun_reproduces_every_error_and_reuses_the_per_scene_model(bench):
    cfg, _, run_storage, report = bench
    model_bytes = run_storage.read_bytes(accuracy.per_scene_key(SCENE, 2))
    again = accuracy.run_accuracy(cfg, run_storage, per_scene_epochs=2, noise_fractions=(0.0, 0.5, 1.0))
    assert run_storage.read_bytes(accuracy.per_scene_key(SCENE, 2)) == model_bytes

    def errors(r):
        rows = [(m, s["median_t_m"], s["median_r_deg"], s["pct"]) for m, v in r["methods"].items() for s in v["scenes"]]
        return rows + [(row["fraction"], row["average"]["median_t_m"], row["average"]["median_r_deg"])
                       for row in _noise_rows(r)]

    assert errors(again) == errors(report)
    # The heads' coordinates are recomputed: equal up to float32 rounding of the forward pass.
    first, second = report["query_coordinates"]["scenes"][0], again["query_coordinates"]["scenes"][0]
    for key in ("median_m", "within_px", "within_px_depth_error_m"):
        assert second[key] == pytest.approx(first[key], rel=1e-6)
    assert second["within"] == pytest.approx(first["within"], abs=1e-6) and second["cells"] == first["cells"]


def test_noise_widths_option_parses_metres_and_names_bad_input():
    assert accuracy._half_widths("0.1,0.5,2") == (0.1, 0.5, 2.0)
    for bad in ("0.1,x", "", "-0.1"):
        with pytest.raises(argparse.ArgumentTypeError, match="half-widths >= 0 in metres"):
            accuracy._half_widths(bad)
