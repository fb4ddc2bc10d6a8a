"""``lightfall flatten OUT.usdc SELF_CONTAINED.usdc``: one file without clips or references."""

from __future__ import annotations

from lightfall.output.flatten import flatten


def register(sub) -> None:
    p = sub.add_parser("flatten", help="write one self-contained USD file from an output (clips, assets inlined)",
                       description="Flatten the composed stage of a lightfall output: the value clips' samples "
                       "(written with --writers > 1) and referenced prototype assets are copied into one file "
                       "that reads no other.")
    p.add_argument("input", help="a .usdc/.usda/.usd written by lightfall run")
    p.add_argument("output", help="the self-contained .usdc/.usda/.usd to write")
    p.add_argument("--format", choices=("usdc", "usda"), help="USD encoding (default: from the file name)")
    p.set_defaults(func=run)


def run(args) -> int:

    out = flatten(args.input, args.output, format=args.format)
    print(f"wrote {out}")
    return 0
