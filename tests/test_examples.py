"""Every example and benchmark runs end to end with small arguments and prints its figures
(they are not timed here: speed is what the benchmarks print, not what tests assert)."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from conftest import ROOT, shared


def run(script: str, *args: str, cwd=None) -> str:
    res = subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True,
                         text=True, cwd=cwd or ROOT, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return res.stdout


@pytest.mark.slow
def test_reproduce_paper(tmp_path):
    out = run("examples/reproduce_paper.py", str(shared("floor_cnn_estimates")), "--out",
              str(tmp_path), "--runs", "2")
    assert "pf_upper.translation" in out
    assert (tmp_path / "cells" / "stream=floor__preset=paper__names=none" / "report.md").exists()
    assert (tmp_path / "summary.csv").exists()
    assert (tmp_path / "summary.json").exists()


@pytest.mark.slow
def test_compare_and_bound(tmp_path):
    data = shared()
    out = run("examples/compare_pf_vs_smoothed.py", "--data", str(data), "--out", str(tmp_path),
              "--runs", "1", "--scenes", "heads", "--motions", "oracle", "--particles", "300")
    assert "heads_dsac_rgb/oracle" in out and (tmp_path / "compare_max.png").exists()
    out = run("examples/smoothing_bound.py", "--data", str(data / "7scenes_relocalizer_estimates"),
              "--scenes", "heads")
    assert "heads_dsac_rgb" in out
    out = run("examples/prior_noise_check.py", "--data",
              str(data / "7scenes_relocalizer_estimates"), "--scenes", "heads", "--methods",
              "dsac_rgb")
    row = out.splitlines()[1].split()
    assert row[0] == "heads_dsac_rgb" and float(row[1]) >= 1 and float(row[2]) >= 1
    assert float(row[6]) >= 1 and 0 <= float(row[7]) < 1         # demeaned tau, mean share
    assert 0 <= float(row[8]) < 1                                  # the world frame's share


@pytest.mark.slow
def test_ablation():
    out = run("examples/pf_ablation.py", str(shared("floor_cnn_estimates")), "--runs", "1")
    assert "augmented MCL" in out and "progressive correction" in out


@pytest.mark.slow
def test_cnn_real_tum(tmp_path):
    # one motion of the four (the loop over them is the same for each): the RGB-D odometry's,
    # whose folder the bias check reads; the monocular odometry is then not computed
    out = run("examples/cnn_real_tum.py", str(shared("tum_fr1_rpy_10hz")), "--out", str(tmp_path),
              "--train-fraction", "0.9", "--epochs", "1", "--runs", "1", "--motions", "vo-rgbd")
    assert "recall@1" in out and (tmp_path / "summary.json").exists()
    s = json.loads((tmp_path / "summary.json").read_text())
    assert list(s["motions"]) == ["vo-rgbd"] and s["vo"] and s["vo_mono"] is None
    out = run("examples/query_bias_check.py", str(tmp_path / "model"), str(tmp_path / "vo-rgbd"),
              "--frames", "8")
    query = out.splitlines()[-1].split()
    assert query[0] == "query" and 0 <= float(query[-2]) <= 1 and 0 <= float(query[-1]) <= 1


def main_synth(out) -> bool:
    from hybridloc.cli.main import main
    return main(["synth", "--out", str(out), "--frames", "40", "--quiet"]) == 0


# the benchmarks' smoke runs, in five tests so that the test command's workers share them

def test_filter_and_graph_benchmarks_run():
    assert "ratio loop / vectorized" in run("benchmarks/pf_throughput.py", "--steps", "2",
                                            "--max-particles", "1000", "--loop-steps", "1")
    assert "ratio" in run("benchmarks/backend_cost.py", "--lengths", "200", "--windows", "10",
                          "--repeats", "1")
    out = run("benchmarks/karcher_passes.py", "--particles", "2000", "--reps", "1")
    assert "same mean: True" in out and "ratio of the medians" in out
    out = run("benchmarks/anees_coverage.py", "--streams", "10")
    assert sum(ln.startswith("| 0.") for ln in out.splitlines()) == 12


def test_render_and_cnn_benchmarks_run(tmp_path):
    assert "frames/s" in run("benchmarks/synth_speed.py", "--frames", "10")
    out = run("benchmarks/cnn_stages.py", "--frames", "20", "--out", str(tmp_path))
    head = next(ln for ln in out.splitlines() if ln.startswith("| variant"))
    row = next(ln for ln in out.splitlines() if ln.startswith("| default"))
    cols = dict(zip([c.strip() for c in head.split("|")], [c.strip() for c in row.split("|")]))
    # the default localizes most of a rendered loop (10 frames localized none: a weak check)
    assert 0 < float(cols["median dt (m)"]) < 0.05 and float(cols["failures"]) < 0.5


def test_localizer_and_noise_benchmarks_run():
    out = run("benchmarks/localizer_latency.py", "--data",
              str(shared("7scenes_relocalizer_estimates")), "--frames", "40", "--lag", "10")
    assert out.count(" total ") == 4 and "p95 ms" in out
    out = run("benchmarks/measurement_noise.py", "--data",
              str(shared("7scenes_relocalizer_estimates")), "--scenes", "heads")
    assert out.splitlines()[1].split()[0] == "heads_dsac_rgb"


def test_vo_benchmarks_run(tmp_path):
    syn = tmp_path / "syn"
    assert main_synth(syn)
    out = run("benchmarks/vo_accuracy.py", str(syn), "--frames", "12")
    assert "klt + dense" in out and "sift + dense" in out and "floor learned on" in out
    out = run("benchmarks/vo_mono.py", str(syn), "--frames", "12", "--opencv", "--stages")
    assert "mono (hybridloc)" in out and "cv2.slam.VisualOdometry" in out
    assert "ms per frame (1 OpenCV thread(s)): total" in out and "; SIFT " in out


def test_vo_error_sources_benchmark_runs():
    out = run("benchmarks/vo_error_sources.py", str(shared("tum_fr1_rpy_10hz")), "--frames", "8",
              "--calibration-pairs", "12")
    assert out.count("dense where it confirms") == 6 and "information-weighted" in out
    assert "blend, learned" in out and "blend weights of the dense pose" in out


@pytest.mark.slow
def test_online_localization(tmp_path):
    out = run("examples/online_localization.py", str(shared("tum_fr1_rpy_10hz")), "--out",
              str(tmp_path), "--train-fraction", "0.9", "--epochs", "1", "--speed", "4")
    s = json.loads((tmp_path / "online_summary.json").read_text())
    assert s["frames_localized"] + s["dropped"] == s["frames_offered"] and s["frames_localized"] > 0
    assert {"cnn", "filter", "isam2", "total"} <= set(s["latency_ms"])
    assert "frames offered" in out and "p95 ms" in out


def _summary(path, rows) -> None:
    import csv
    cols = ["cell", "stream", "backend.robust", "backend.prior_shared", "motion.source",
            "estimate", "runs", "translation_mean", "translation_max", "translation_mean_ratio",
            "translation_max_ratio", "anees"]
    with open(path / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in cols})


def _loso(tmp_path, vals: dict, axis: str, metric: str, *args: str) -> dict:
    """leave_one_scene_out.py on a summary of one cell per scene and value (``vals``: scene ->
    value -> metric); its report."""
    rows = [{"cell": f"{s}_{k}", "stream": f"{s}_x", axis: k, "estimate": "isam2_causal",
             metric: v} for s, kv in vals.items() for k, v in kv.items()]
    _summary(tmp_path, rows)
    run("examples/leave_one_scene_out.py", str(tmp_path), "--axis", axis, *args)
    name = f"loso_{axis.replace('.', '_')}{'_' + metric if args else ''}.json"
    return json.loads((tmp_path / name).read_text())


def test_leave_one_scene_out_chooses_on_the_other_scenes(tmp_path):
    """Kernel 'a' is best on chess and fire, 'b' on heads: held-out heads gets 'a' (chosen on
    chess and fire), held-out chess gets 'b' (on fire and heads: a 0.3+0.5 > b 0.4+0.2)."""
    vals = {"chess": {"a": 0.1, "b": 0.9}, "fire": {"a": 0.3, "b": 0.4},
            "heads": {"a": 0.5, "b": 0.2}}
    rep = _loso(tmp_path, vals, "backend.robust", "translation_mean_ratio")
    assert rep["heads"]["chosen"] == "a" and rep["heads"]["best_in_hindsight"] == "b"
    assert rep["chess"]["chosen"] == "b" and rep["chess"]["held_out"] == 0.9
    assert rep["fire"]["chosen"] == "a" and rep["fire"]["chosen_on"] == ["chess", "heads"]


def test_leave_one_scene_out_by_log_distance_to_a_target(tmp_path):
    """--metric anees --log-distance-to 6: beta 0.1 puts chess at 6 and fire at 3, beta 0 at
    24 and 12 (|log| 0 + 0.69 against 1.39 + 0.69): held-out heads gets 0.1 though 0 is right
    there (6 against 2); held-out chess gets 0 (fire 0.69 + heads 0 against 0.69 + 1.10),
    held-out fire 0.1 (chess 0 + heads 1.10 against 1.39 + 0)."""
    vals = {"chess": {"0.0": 24.0, "0.1": 6.0}, "fire": {"0.0": 12.0, "0.1": 3.0},
            "heads": {"0.0": 6.0, "0.1": 2.0}}
    rep = _loso(tmp_path, vals, "backend.prior_shared", "anees", "--metric", "anees",
                "--log-distance-to", "6")
    assert rep["heads"]["chosen"] == "0.1" and rep["heads"]["best_in_hindsight"] == "0.0"
    assert rep["heads"]["held_out"] == pytest.approx(math.log(3))
    assert rep["chess"]["chosen"] == "0.0"
    assert rep["fire"]["chosen"] == "0.1"


def test_seven_scenes_targets_against_the_running_mean(tmp_path):
    rows = [{"cell": f"c{k}", "stream": "heads_dsac_rgb", "motion.source": "oracle",
             "estimate": "isam2_causal", "translation_mean": m, "translation_max": 0.01,
             "translation_mean_ratio": r, "translation_max_ratio": 0.2, "anees": a}
            for k, (m, r, a) in enumerate([(0.004, 0.33, 4.0), (0.006, 0.49, 13.5)])]
    _summary(tmp_path, rows)
    out = run("examples/seven_scenes_targets.py", str(tmp_path), "--data", str(shared()))
    rep = json.loads((tmp_path / "targets_7scenes.json").read_text())["heads_dsac_rgb"]
    assert rep["seeds"] == 2 and rep["mean_ratio"] == 0.49 and rep["causal_mean"] == 0.006
    assert rep["targets"]["mean <= raw/2"] and rep["targets"]["worst <= raw/3"]
    assert rep["targets"]["mean <= reference"] == (0.006 <= rep["reference_mean"])
    assert 0.002 < rep["reference_mean"] < rep["raw_mean"]      # averaging helps, not perfect
    assert rep["anees"] == [4.0, 13.5] and rep["anees_in_3_12"] is False   # one seed over 12
    assert "heads_dsac_rgb" in out and "0 of 1 streams inside 3-12" in out


@pytest.mark.slow
def test_missing_measurements_keeps_one_in_n_on_every_ground_truth_frame(tmp_path):
    out = run("examples/missing_measurements.py", str(shared()), "--out", str(tmp_path),
              "--every", "3", "--frames", "150", "--streams", "heads_as")
    row = next(line for line in out.splitlines() if line.startswith("| heads_as |"))
    assert len(row.split("|")) == 9
    info = json.loads((tmp_path / "heads_as_every3_150_s0" / "metrics.json").read_text())["info"]
    assert info["frames"] == 150 and info["frames_without_measurement"] == 100
