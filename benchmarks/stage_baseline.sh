#!/bin/sh
# Stage an earlier revision as a baseline of the next GPU run: `sh benchmarks/stage_baseline.sh REV`
# after the project wheel is staged in .gpu/proj (again for each baseline). Builds REV's wheel and
# copies its benchmarks/ into .gpu/proj/old-REV; benchmarks/gpu_run.sh then times each staged
# revision's advance step at 4e6 bodies on the same card, before the current tree's cases
# (log.txt, lines "baseline ...").
set -eu
rev=${1:?usage: sh benchmarks/stage_baseline.sh REV}
py=${PYTHON:-.venv/bin/python}
tmp=$(mktemp -d)
git worktree add -f --detach "$tmp/tree" "$rev" > /dev/null
dir=.gpu/proj/old-$(git rev-parse --short "$rev")
rm -rf "$dir" && mkdir -p "$dir"
"$py" -m pip wheel "$tmp/tree" --no-deps -q -w "$dir/"
cp -r "$tmp/tree/benchmarks" "$dir/" && rm -rf "$dir/benchmarks/results"
git rev-parse --short "$rev" > "$dir/REVISION"
git worktree remove --force "$tmp/tree" && rm -rf "$tmp"
echo "staged $(cat "$dir/REVISION") in $dir"
