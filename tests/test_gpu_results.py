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
