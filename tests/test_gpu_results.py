"""benchmarks/gpu_results.py: a device call's files filed as results, by the card and the
revision they were measured on (nothing measured here: the files of an earlier call)."""

import json
import shutil
from pathlib import Path

from benchmarks.gpu_results import card_name, main

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"


def test_device_calls_files_are_filed_by_card_and_revision(tmp_path, capsys):
    """Two calls' folders (the benchmarks and the shot in one, the CUDA tests and end to end in
    the other) become <card>-<rev>*.json / -shot-<split>.json / -end-to-end.json /
    -cuda-tests.txt / -log.md, each figure as the call wrote it, and the summary quotes the
    step at 4e6 bodies and the shot's ratios to flat."""
    one, two = tmp_path / "call1", tmp_path / "call2"
    one.mkdir()
    two.mkdir()
    shutil.copy(RESULTS / "h200-5f287a6.json", one / "gpu.json")
    shutil.copy(RESULTS / "h200-5f287a6.md", one / "gpu.md")
    shots = [json.loads((RESULTS / f"h200-5f287a6-shot-{s}.json").read_text()) for s in ("queue", "none")]
    (one / "shot.jsonl").write_text("".join(json.dumps(s) + "\n" for s in shots))
    (one / "log.txt").write_text("NVIDIA H200\nbaseline be3ce95 advance_graph.4000000 10640983588.6\n")
    shutil.copy(RESULTS / "h200-5f287a6-cuda-tests.txt", two / "cuda-tests.txt")
    runs = json.loads((RESULTS / "h200-5f287a6-end-to-end.json").read_text())["runs"]
    (two / "end-to-end.jsonl").write_text("".join(json.dumps(r) + "\n" for r in runs))
    (two / "ncu.txt").write_text("== ncu: 4e6 bodies\n    Duration    us    258.1\n    noise line\n")
    out = tmp_path / "results"
    assert main([str(one), str(two), "--out", str(out), "--suffix=-x"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["h200-5f287a6-x-cuda-tests.txt", "h200-5f287a6-x-end-to-end.json", "h200-5f287a6-x-log.md",
                     "h200-5f287a6-x-shot-none.json", "h200-5f287a6-x-shot-queue.json", "h200-5f287a6-x.json",
                     "h200-5f287a6-x.md"]
    assert json.loads((out / "h200-5f287a6-x-shot-queue.json").read_text()) == shots[0]
    e2e = json.loads((out / "h200-5f287a6-x-end-to-end.json").read_text())
    assert e2e["device_name"] == "NVIDIA H200" and e2e["git"] == "5f287a6" and e2e["runs"] == runs
    log = (out / "h200-5f287a6-x-log.md").read_text()
    assert "baseline be3ce95" in log and "Duration" in log and "noise line" not in log
    text = capsys.readouterr().out
    assert "baseline be3ce95 advance_graph.4000000" in text
    assert "advance_graph.4000000 body_steps_per_s 7.3" in text  # 7.30e9, as docs/performance.md quotes
    assert "shot split queue:" in text and "terrain_1e6 2.99e+08 (0.087)" in text
    assert (out / "h200-5f287a6-x-cuda-tests.txt").read_text() == (RESULTS / "h200-5f287a6-cuda-tests.txt").read_text()
    assert "CUDA tests: 613 passed, 0 failed" in text  # its four shards summed, as docs/performance.md quotes


def test_card_names():
    assert card_name("NVIDIA H200") == "h200" and card_name("NVIDIA H100 80GB HBM3") == "h100"
    assert card_name("") == "gpu"


def test_several_benchmark_calls_and_a_staged_shot_baseline_are_all_filed(tmp_path, capsys):
    """Two calls' gpu.json (the flat step's cases, then the set-up's) are filed as one
    <card>-<rev>.json holding both calls' cases and each call's command line; a shot line of a
    staged baseline (gpu_run.sh SHOT_OLD) is filed beside the revision's own line under the
    same split, not over it, and does not name the revision of the files."""
    one, two = tmp_path / "call1", tmp_path / "call2"
    one.mkdir()
    two.mkdir()
    flat = json.loads((RESULTS / "h200-5f287a6.json").read_text())
    later = {"meta": dict(flat["meta"], argv=["--filter", "^setup$"], date="2026-12-24T12:00:00"),
             "results": [{"name": "setup.1000000", "metric": "s", "median": 1.1, "min": 1.0, "max": 1.2}]}
    (one / "gpu.json").write_text(json.dumps(flat))
    (two / "gpu.json").write_text(json.dumps(later))
    shutil.copy(RESULTS / "h200-5f287a6.md", one / "gpu.md")
    (two / "gpu.md").write_text("| setup.1000000 | 1.1 s |\n")
    own = json.loads((RESULTS / "h200-5f287a6-shot-queue.json").read_text())
    old = dict(own, git="0123abc", baseline="0123abc", body_steps_per_s={"flat": [2.0e9], "terrain_1e6": [5.0e8]})
    (two / "shot.jsonl").write_text(json.dumps(old) + "\n" + json.dumps(own) + "\n")
    out = tmp_path / "results"
    assert main([str(one), str(two), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["h200-5f287a6-shot-queue-baseline-0123abc.json", "h200-5f287a6-shot-queue.json",
                     "h200-5f287a6.json", "h200-5f287a6.md"]
    filed = json.loads((out / "h200-5f287a6.json").read_text())
    assert filed["results"] == flat["results"] + later["results"]
    assert [c["argv"] for c in filed["meta"]["calls"]] == [flat["meta"]["argv"], ["--filter", "^setup$"]]
    md = (out / "h200-5f287a6.md").read_text()
    assert md.startswith((RESULTS / "h200-5f287a6.md").read_text()) and md.endswith("| setup.1000000 | 1.1 s |\n")
    assert json.loads((out / "h200-5f287a6-shot-queue-baseline-0123abc.json").read_text()) == old
    assert json.loads((out / "h200-5f287a6-shot-queue.json").read_text()) == own
    text = capsys.readouterr().out
    assert "setup.1000000 s 1.1" in text and "shot split queue (baseline 0123abc): flat 2e+09 (1.000)" in text
