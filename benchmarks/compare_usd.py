"""Compare two USD outputs exactly: every attribute of every prim at every time code.

``python -m benchmarks.compare_usd A B`` where A and B are two USD files, or two folders: then
every ``*.usd*`` file of A (searched recursively) is compared with the file of the same relative
path under B, and a file present on one side only is a difference. For each pair of layers the
tool opens both as stages (``Usd.Stage.Open``) and checks that

- the same prims exist (all prims, inactive and abstract ones included);
- each prim has the same type name and the same attributes, with the same time samples
  (``GetTimeSamples``), and at each time code, and at the default time, the same value
  (exact equality of the value as Python sees it: ``numpy.array_equal`` for arrays, so a
  single bit of one float differs);
- the same relationships with the same targets;
- the same stage metadata (start/end time code, frames per second, up axis, metres per unit).

It prints one line per difference (at most ``--max`` of them per pair) and a summary line, and
exits 0 when everything is identical, 1 otherwise. It is how a refactoring shows that the output
is bit-identical on the bundled scenes: write each scene with the old and the new code into two
folders, then compare the folders.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _value(v):
    """A USD value as something exactly comparable: arrays as NumPy arrays (Vt arrays convert),
    everything else as is."""
    if v is None:
        return None
    if hasattr(v, "__len__") and not isinstance(v, str):
        try:
            return np.asarray(v)
        except Exception:  # noqa: BLE001 - a value NumPy cannot hold is compared as is
            return v
    return v


def _same(a, b) -> bool:
    a, b = _value(a), _value(b)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        if a.dtype.kind == "f" or b.dtype.kind == "f":
            return a.shape == b.shape and np.array_equal(a, b, equal_nan=True) \
                and a.tobytes() == b.tobytes()
        return a.shape == b.shape and np.array_equal(a, b)
    return a == b


def compare_stages(path_a: Path, path_b: Path, limit: int = 20) -> list[str]:
    """The differences between two USD files, one line each (empty when identical)."""
    from pxr import Usd

    sa, sb = Usd.Stage.Open(str(path_a)), Usd.Stage.Open(str(path_b))
    diffs: list[str] = []

    def note(msg):
        diffs.append(msg)

    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "framesPerSecond", "upAxis", "metersPerUnit"):
        ma, mb = sa.GetMetadata(key), sb.GetMetadata(key)
        if not _same(ma, mb):
            note(f"stage metadata {key}: {ma!r} != {mb!r}")
    pred = Usd.PrimAllPrimsPredicate
    prims_a = {str(p.GetPath()): p for p in Usd.PrimRange.Stage(sa, pred)}
    prims_b = {str(p.GetPath()): p for p in Usd.PrimRange.Stage(sb, pred)}
    for path in sorted(set(prims_a) ^ set(prims_b)):
        note(f"prim {path} only in {'A' if path in prims_a else 'B'}")
    for path in sorted(set(prims_a) & set(prims_b)):
        pa, pb = prims_a[path], prims_b[path]
        if pa.GetTypeName() != pb.GetTypeName():
            note(f"{path}: type {pa.GetTypeName()} != {pb.GetTypeName()}")
        if pa.IsActive() != pb.IsActive():
            note(f"{path}: active {pa.IsActive()} != {pb.IsActive()}")
        attrs_a = {a.GetName(): a for a in pa.GetAttributes()}
        attrs_b = {a.GetName(): a for a in pb.GetAttributes()}
        for name in sorted(set(attrs_a) ^ set(attrs_b)):
            note(f"{path}.{name} only in {'A' if name in attrs_a else 'B'}")
        for name in sorted(set(attrs_a) & set(attrs_b)):
            aa, ab = attrs_a[name], attrs_b[name]
            ta, tb = aa.GetTimeSamples(), ab.GetTimeSamples()
            if list(ta) != list(tb):
                note(f"{path}.{name}: time samples differ ({len(ta)} vs {len(tb)})")
                continue
            if not _same(aa.Get(Usd.TimeCode.Default()), ab.Get(Usd.TimeCode.Default())):
                note(f"{path}.{name}: default value differs")
            for t in ta:
                if not _same(aa.Get(t), ab.Get(t)):
                    note(f"{path}.{name} @ {t}: value differs")
                    if len(diffs) >= limit:
                        return diffs
        rels_a = {r.GetName(): list(r.GetTargets()) for r in pa.GetRelationships()}
        rels_b = {r.GetName(): list(r.GetTargets()) for r in pb.GetRelationships()}
        if rels_a != rels_b:
            note(f"{path}: relationships differ")
        if len(diffs) >= limit:
            return diffs
    return diffs


def _pairs(a: Path, b: Path):
    if a.is_file() or b.is_file():
        return [(a, b)], []
    files_a = {p.relative_to(a) for p in a.rglob("*.usd*")}
    files_b = {p.relative_to(b) for p in b.rglob("*.usd*")}
    missing = [f"{r} only in {'A' if r in files_a else 'B'}" for r in sorted(files_a ^ files_b)]
    return [(a / r, b / r) for r in sorted(files_a & files_b)], missing


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="a USD file or a folder of them")
    ap.add_argument("b", type=Path, help="the USD file or folder to compare it with")
    ap.add_argument("--max", type=int, default=20, help="differences printed per file pair (default 20)")
    args = ap.parse_args(argv)
    pairs, missing = _pairs(args.a, args.b)
    for line in missing:
        print(line)
    bad = len(missing)
    for pa, pb in pairs:
        diffs = compare_stages(pa, pb, args.max)
        for d in diffs:
            print(f"{pa.name}: {d}")
        bad += bool(diffs)
        print(f"{'DIFFERENT' if diffs else 'identical'}: {pa} vs {pb}")
    print(f"{len(pairs)} file pairs compared, {bad} with differences" + (f", {len(missing)} unmatched" if missing else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
