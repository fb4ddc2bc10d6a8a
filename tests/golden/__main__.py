"""``python -m tests.golden regen``: rewrite the golden trajectories (see tests/golden/__init__.py)."""

import sys

from tests.golden import regen

if __name__ == "__main__":
    if sys.argv[1:] != ["regen"]:
        print("usage: python -m tests.golden regen", file=sys.stderr)
        sys.exit(2)
    for p in regen():
        print(f"wrote {p} ({p.stat().st_size / 1024:.1f} KiB)")
