#!/bin/sh
# Stage an earlier revision as the baseline of the next GPU run: `sh benchmarks/stage_baseline.sh REV`
# after the project wheel is staged in .gpu/proj. Builds REV's wheel and copies its
# benchmarks/ into .gpu/proj/old; benchmarks/gpu_run.sh then times REV's advance step at 4e6
# bodies on the same card, before the current tree's cases (log.txt, lines "baseline ...").
set -eu
rev=${1:?usage: sh benchmarks/stage_baseline.sh REV}
py=${PYTHON:-.venv/bin/python}
tmp=$(mktemp -d)
git worktree add -f --detach "$tmp/tree" "$rev" > /dev/null
rm -rf .gpu/proj/old && mkdir -p .gpu/proj/old
"$py" -m pip wheel "$tmp/tree" --no-deps -q -w .gpu/proj/old/
cp -r "$tmp/tree/benchmarks" .gpu/proj/old/ && rm -rf .gpu/proj/old/benchmarks/results
git rev-parse --short "$rev" > .gpu/proj/old/REVISION
git worktree remove --force "$tmp/tree" && rm -rf "$tmp"
echo "staged $(cat .gpu/proj/old/REVISION) in .gpu/proj/old"
