#!/usr/bin/env python3
"""The wgpu A/B's round-1 winners, for `scripts/device.sh wgpuab`'s second round.

Usage: wgpuab-winners.py [--most N] DIR VARIANT...

Reads DIR/bench-wgpuab-<tag>-r1.json for the defaults ("-") and each
VARIANT (the same comma-joined settings device.sh takes, e.g.
"ROW_SHUFFLE=1,ROW_THREADS=256") and prints, one a line, the variants whose
expert tick is at least 1 % faster than the defaults' at every history
length and whose append is at most 3 % slower at any, fastest first (by the
sum of their ticks; the N fastest with --most), then, where two or more
won, the merge of them all: every winner's settings, a setting of a variable two winners set differently
taken from the faster one. Prints nothing where none won, or where the
defaults' file is missing.
"""
import json
import os
import sys


def tag(variant):
    """A variant's file tag, as device.sh's wgpu_variant writes it."""
    if variant == "-":
        return "defaults"
    return variant.lower().replace("_", "-").replace(",", ".").replace("=", "")


def medians(path):
    """{(stage, frames): median ms} of one bench JSON, or None."""
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, ValueError):
        return None
    out = {}
    for s in d.get("stages", []):
        out[(s["stage"], s["history_frames"])] = s["timing"]["median_ms"]
    return out


def main():
    args = sys.argv[1:]
    most = None
    if args[:1] == ["--most"]:
        most, args = int(args[1]), args[2:]
    folder, variants = args[0], args[1:]
    base = medians(os.path.join(folder, "bench-wgpuab-defaults-r1.json"))
    if not base:
        return
    ticks = [k for k in base if k[0] == "expert tick"]
    appends = [k for k in base if k[0].startswith("append")]
    won = []
    for v in variants:
        m = medians(os.path.join(folder, f"bench-wgpuab-{tag(v)}-r1.json"))
        if not m or any(k not in m for k in ticks + appends):
            continue
        faster = all(m[k] <= 0.99 * base[k] for k in ticks)
        append_ok = all(m[k] <= 1.03 * base[k] for k in appends)
        if ticks and faster and append_ok:
            won.append((sum(m[k] for k in ticks), v))
    won.sort()
    for _, v in won[:most]:
        print(v)
    if len(won) > 1:
        merged = {}
        # Slowest first, so that the faster winners' settings overwrite.
        for _, v in reversed(won):
            for setting in v.split(","):
                var, _, value = setting.partition("=")
                merged[var] = value
        combo = ",".join(f"{k}={v}" for k, v in sorted(merged.items()))
        if combo not in [v for _, v in won]:
            print(combo)


if __name__ == "__main__":
    main()
