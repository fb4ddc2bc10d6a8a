#!/bin/sh
# One measuring run on a machine with a GPU, with lightfall and its dependencies importable
# (here after `. .gpu/bin/env`, which installs the staged wheels), in this order (what matters
# most first: a call cut short keeps what it wrote): the staged baselines, the GPU benchmark
# cases (with the NumPy and scalar baselines on the same host's CPU), the shot kernel
# (T_SHOT), each kernel's time in the runs of TIMING_SPECS (a staged baseline's in those of
# OLD_TIMING_SPECS, after its step), the CUDA pass of the kernel tests,
# the end-to-end autumn_forest run into a .usdc on disk (one writer and W parallel clip writers
# side by side), and an Nsight Compute profile of the advance launches.
# T_OLD / T_BENCH / T_TEST / T_NCU / T_RUN = 0 skip a part (T_OLD: each baseline revision staged by
# benchmarks/stage_baseline.sh, if any); T_SHOT > 0 also times the shot kernel (benchmarks/shot.py)
# under each split of SHOT_SPLITS, after the staged revisions of SHOT_OLD. Results go under $OUT
# (at most 8 files: log.txt, cuda-tests.txt, bench_stdout.txt, gpu.json, gpu.md, ncu.txt,
# end-to-end.jsonl (a line a run: one writer, then W), shot.jsonl (a line a split or baseline)).
set -u
export LIGHTFALL_CACHE="$PWD/.gpu/dbcache"
# the commit the wheel was built from (written beside it: git rev-parse --short HEAD > .gpu/proj/REVISION)
[ -f .gpu/proj/REVISION ] && export LIGHTFALL_GIT_REVISION="$(cat .gpu/proj/REVISION)"
# run outside the source tree, so that `lightfall` is the installed wheel (with lightfall.kernels)
root=$PWD
work=/tmp/lightfall-work && rm -rf "$work" && mkdir -p "$work"
cp -r benchmarks tests scenes docs pyproject.toml README.md "$work/" && cd "$work"
log="$OUT/log.txt"
# each kernel's time in the runs of $1 ("bodies [profile_advance options]", specs apart by commas:
# e.g. "1000000 --terrain 1000000"), T_TIMING s each, the log's headings labelled $2; from the
# current directory's benchmarks/ (a variant whose kernels are not in the cache builds them first)
kernel_times() {
  IFS_OLD=$IFS; IFS=,
  for spec in $1; do
    IFS=$IFS_OLD
    echo "== timing$2: $spec" >> "$log"
    timeout "${T_TIMING:-90}" python3 -m benchmarks.profile_advance $spec --frames 8 --timing 2>&1 | grep '^profile_advance' >> "$log"
    IFS=,
  done
  IFS=$IFS_OLD
}
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; nproc; grep -m1 'model name' /proc/cpuinfo;
  df -h /tmp; free -g; echo "disk write /tmp (2 GiB, fdatasync):";
  dd if=/dev/zero of=/tmp/lightfall-dd bs=1M count=2048 conv=fdatasync 2>&1 | tail -1; rm -f /tmp/lightfall-dd
} > "$log" 2>&1
for old in "$root"/.gpu/proj/old*; do
  [ -d "$old" ] && [ "${T_OLD:-60}" -gt 0 ] || continue
  # a staged baseline revision (benchmarks/stage_baseline.sh), on this card, in its own process
  rm -rf /tmp/lightfall-old /tmp/lightfall-old-run && mkdir -p /tmp/lightfall-old-run
  python3 -m pip install -q --no-index --no-deps --no-compile --upgrade --target /tmp/lightfall-old \
    "$old"/*.whl && cp -r "$old/benchmarks" /tmp/lightfall-old-run/ \
    && (cd /tmp/lightfall-old-run && PYTHONPATH=/tmp/lightfall-old:/root/site timeout "${T_OLD:-60}" python3 -c \
      "import warp as wp; wp.config.log_level = wp.LOG_WARNING; from benchmarks.advance import run
for r in run('cuda:0', n_values=(4_000_000,), frames=50, repeat=3, warmup_frames=300): print('baseline', '$(cat "$old/REVISION")', r['name'], r['value'])" \
      >> "$log" 2>&1)
  # and its kernels' times in the runs of OLD_TIMING_SPECS (its own profile_advance), beside the
  # current tree's TIMING_SPECS below
  [ -n "${OLD_TIMING_SPECS:-}" ] && (cd /tmp/lightfall-old-run && export PYTHONPATH=/tmp/lightfall-old:/root/site \
    && kernel_times "$OLD_TIMING_SPECS" " (baseline $(cat "$old/REVISION"))")
done
grep '^baseline' "$log"
[ "${T_BENCH:-360}" -gt 0 ] && timeout "${T_BENCH:-360}" python3 -m benchmarks --device cuda:0 --repeat 2 \
  --filter "${BENCH_FILTER:-bandwidth|^advance|wind_update|rk4|^memory$|numpy|scalar}" \
  --out "$OUT" > "$OUT/bench_stdout.txt" 2>&1
tail -50 "$OUT/bench_stdout.txt"
if [ "${T_SHOT:-0}" -gt 0 ]; then
  # a staged baseline revision's shot kernel first (SHOT_OLD: revisions staged by
  # benchmarks/stage_baseline.sh, under "ahead"), in its own process
  for rev in ${SHOT_OLD:-}; do
    old="$root/.gpu/proj/old-$rev"
    [ -d "$old" ] || continue
    rm -rf /tmp/lightfall-old /tmp/lightfall-old-run && mkdir -p /tmp/lightfall-old-run
    echo "== shot: baseline $rev, split ahead" >> "$log"
    python3 -m pip install -q --no-index --no-deps --no-compile --upgrade --target /tmp/lightfall-old \
      "$old"/*.whl && cp -r "$old/benchmarks" /tmp/lightfall-old-run/ \
      && (cd /tmp/lightfall-old-run && LIGHTFALL_GIT_REVISION="$rev" PYTHONPATH=/tmp/lightfall-old:/root/site \
        timeout "${T_SHOT}" python3 -m benchmarks.shot --device cuda:0 --bodies "${SHOT_BODIES:-1000000}" --frames 48 \
        --repeat 3 --split ahead --out /tmp/lightfall-shot --name "shot-old-$rev" >> "$log" 2>&1)
    [ -f "/tmp/lightfall-shot/shot-old-$rev.json" ] && python3 -c "import json, sys; d = json.load(open(sys.argv[1]))
d['split'] = 'ahead'; d['baseline'] = sys.argv[2]; print(json.dumps(d))" "/tmp/lightfall-shot/shot-old-$rev.json" "$rev" \
      >> "$OUT/shot.jsonl"
  done
  # the shot kernel against the flat step of the same run, once for each split of SHOT_SPLITS
  # (an entry SPLIT or SPLIT:K, K the body ranges of LaunchOptions.overlap)
  # (and for each of SHOT_GRIDS, on and/or off: --triangle-grid, a terrain's triangles by cell;
  # and for each of SHOT_NEAR_CAPS, "default" or a cap: --near-max-registers)
  for entry in ${SHOT_SPLITS:-queue none}; do
    split=${entry%%:*}; overlap=1; [ "$entry" != "$split" ] && overlap=${entry#*:}
    for grid in ${SHOT_GRIDS:-on}; do
    for near in ${SHOT_NEAR_CAPS:-default}; do
      name="shot-$entry"; [ "$grid" = on ] || name="$name-grid-$grid"
      near_arg=""; [ "$near" = default ] || { near_arg="--near-max-registers $near"; name="$name-near-r$near"; }
      echo "== shot: split $split, overlap $overlap, triangle grid $grid, near cap $near" >> "$log"
      timeout "${T_SHOT}" python3 -m benchmarks.shot --device cuda:0 --bodies "${SHOT_BODIES:-1000000}" --frames 48 \
        --repeat 3 --split "$split" --overlap "$overlap" --triangle-grid "$grid" $near_arg --out /tmp/lightfall-shot \
        --name "$name" >> "$log" 2>&1
      # one line a run in shot.jsonl (a device call brings back few files)
      [ -f "/tmp/lightfall-shot/$name.json" ] && python3 -c "import json, sys; d = json.load(open(sys.argv[1]))
d['split'] = sys.argv[2]; print(json.dumps(d))" "/tmp/lightfall-shot/$name.json" "$split" >> "$OUT/shot.jsonl"
    done
    done
  done
fi
# where a step's time goes, kernel by kernel (benchmarks/profile_advance.py --timing)
[ -n "${TIMING_SPECS:-}" ] && kernel_times "$TIMING_SPECS" ""
# the CUDA pass of the test suite, its log kept whole (committed beside the results as
# benchmarks/results/<card>-<rev>-cuda-tests.txt)
tests_log="$OUT/cuda-tests.txt"
{ echo "pytest --device cuda:0 -m 'not slow' ${TESTS:-tests/}"; nvidia-smi --query-gpu=name --format=csv,noheader
  [ -f "$root/.gpu/proj/REVISION" ] && echo "revision $(cat "$root/.gpu/proj/REVISION")"; } > "$tests_log"
# in SHARDS processes side by side (default 4: a fresh machine compiles every kernel variant the
# tests use, on the host's cores), each over a share of the test files, their logs one after another
if [ "${T_TEST:-240}" -gt 0 ]; then
  shards=${SHARDS:-4}
  files=$(ls ${TESTS:-tests/test_*.py})
  k=0
  while [ "$k" -lt "$shards" ]; do
    mine=$(echo "$files" | awk -v k="$k" -v n="$shards" '(NR - 1) % n == k')
    timeout "${T_TEST:-240}" python3 -m pytest -q -p no:cacheprovider --device cuda:0 -m "not slow" $mine \
      > "/tmp/cuda-tests.$k.txt" 2>&1 &
    k=$((k + 1))
  done
  wait
  k=0
  while [ "$k" -lt "$shards" ]; do
    echo "== shard $((k + 1)) of $shards" >> "$tests_log"; cat "/tmp/cuda-tests.$k.txt" >> "$tests_log"
    echo "== pytest --device cuda:0, shard $((k + 1)): $(tail -1 "/tmp/cuda-tests.$k.txt")" >> "$log"
    k=$((k + 1))
  done
fi
tail -3 "$log"
W=${WRITERS:-12}
if [ "${T_RUN:-90}" -gt 0 ]; then
  # compile the kernels first (a fresh machine has no kernel cache), so that set-up times are the run's own
  python3 -m lightfall run scenes/autumn_forest.toml -o /tmp/af-warm.usdc --frames 2 --count-scale 0.001 \
    --device cuda:0 --no-progress > /dev/null 2>&1; rm -f /tmp/af-warm.usdc
  for spec in "1 ${FRAMES_1:-24} 8" "$W ${FRAMES_W:-96} 4"; do
    set -- $spec
    echo "== autumn_forest: $2 frames, writers $1, frames per clip $3" >> "$log"
    timeout "${T_RUN:-90}" python3 -m lightfall run scenes/autumn_forest.toml -o /tmp/af/autumn_forest.usdc \
      --frames "$2" --writers "$1" --frames-per-clip "$3" --device cuda:0 --summary-json "/tmp/autumn_w$1.json" \
      --no-progress >> "$log" 2>&1
    # one line a run in end-to-end.jsonl
    [ -f "/tmp/autumn_w$1.json" ] && python3 -c "import json, sys; print(json.dumps(json.load(open(sys.argv[1]))))" \
      "/tmp/autumn_w$1.json" >> "$OUT/end-to-end.jsonl"
    rm -rf /tmp/af "/tmp/autumn_w$1.json"
  done
fi
sed -n '/== autumn/,$p' "$log"
NCU=$(command -v ncu || ls /usr/local/cuda/bin/ncu /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
if [ "${T_NCU:-150}" -gt 0 ] && [ -n "$NCU" ]; then
  # after 300 warm-up frames (profile_advance's default): advance_bodies once per frame; a spec
  # is "launches-to-skip launches-to-profile [profile_advance options: --mixed, --precise, ...]",
  # specs apart by commas
  specs=${NCU_SPECS:-300 1}
  IFS_OLD=$IFS; IFS=,
  for spec in $specs; do
    IFS=$IFS_OLD
    set -- $spec
    skip=$1 count=$2 && shift 2
    echo "== ncu: 4e6 bodies $*" >> "$OUT/ncu.txt"
    timeout "${T_NCU:-150}" "$NCU" --clock-control none -k regex:advance --launch-skip "$skip" --launch-count "$count" \
      --section SpeedOfLight --section LaunchStats --section Occupancy --section WarpStateStats \
      --section SchedulerStats --section SourceCounters --section MemoryWorkloadAnalysis \
      --metrics smsp__thread_inst_executed_per_inst_executed.ratio,smsp__inst_executed.sum,smsp__thread_inst_executed.sum \
      python3 -m benchmarks.profile_advance 4000000 "$@" >> "$OUT/ncu.txt" 2>&1
    IFS=,
  done
  IFS=$IFS_OLD
  grep -E "^==|profile_advance|advance_|Duration|Registers Per|Achieved Occupancy|Branch Efficiency|Avg. Divergent|thread_inst_executed_per|Memory Throughput|DRAM Throughput|Local" "$OUT/ncu.txt" | head -80
fi
