#!/usr/bin/env python3
"""fastslow next to its peers: one Markdown table from the two JSON reports.

    side_by_side.py FASTSLOW.json PEERS.json [--out TABLE.md]

FASTSLOW.json: `fastslow bench --json` (engine/src/bench.rs `Report`); PEERS.json:
`benches/peers/peers.py bench --out`. One row per stage, history and peer: fastslow's
median, the peer's median, their ratio (peer / fastslow: above 1 means fastslow is
faster), and the stage's floor from fastslow's report (the larger of bytes over the copy
bandwidth and FLOPs over the matrix rate, both measured in fastslow's run). Then the
peers that did not run, with the reason, and the numerical agreement when the peers' run
checked it. Needs only the Python standard library.
"""

import argparse
import json
import sys

STAGES = ["prefill / rebuild", "append (1 frame)", "expert tick"]

PEERS = {
    "hf-eager": "HF LlamaModel, eager",
    "hf-static-eager": "HF LlamaModel, StaticCache, eager",
    "hf-static-cudagraph": "HF LlamaModel, StaticCache, CUDA graph",
    "hf-compile-reduce-overhead": "HF LlamaModel, torch.compile reduce-overhead",
    "hf-compile-default": "HF LlamaModel, torch.compile",
    "torch-eager": "PyTorch expert, eager",
    "torch-cudagraph": "PyTorch expert, CUDA graph",
}


def load(path, what):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        sys.exit(f"error: {path}: cannot read {what} ({e})")


def table(fs, peers):
    fs_rows = {(r["stage"], r["history_frames"]): r for r in fs.get("stages", [])}
    order = {s: i for i, s in enumerate(STAGES)}
    peer_order = {p: i for i, p in enumerate(PEERS)}
    rows = sorted(peers.get("stages", []),
                  key=lambda r: (order.get(r["stage"], 99), r["history_frames"],
                                 peer_order.get(r["peer"], 99), r["peer"]))
    card = peers.get("card", "?")
    where = ", ".join(x for x in (
        fs.get("card") and f"card {fs['card']}",
        fs.get("driver") and f"driver {fs['driver']}",
        fs.get("date_utc"),
    ) if x)
    lines = [
        f"fastslow: `{fs.get('backend', '?')}`{' (' + where + ')' if where else ''}, "
        f"copy {fs.get('copy_gbps', 0):.0f} GB/s, matrix {fs.get('matrix_tflops', 0):.1f} "
        f"TFLOP/s, {fs.get('instruction_tokens', '?')} instruction tokens"
        + (f", `{fs['command']}`" if fs.get("command") else "") + ".  ",
        f"peers: {card} ({peers.get('device', '?')}"
        + (f", driver {peers['driver']}" if peers.get("driver") else "")
        + f"), torch {peers.get('torch', '?')}, transformers {peers.get('transformers', '?')}, "
        f"{peers.get('dtype', '?')}, attention `{peers.get('attn_implementation', '?')}`, "
        f"{peers.get('runs', '?')} runs after {peers.get('warmup', '?')} warm-up.",
        "",
        "| stage | history | fastslow median ms | peer | peer median ms | peer / fastslow | floor ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = fs_rows.get((r["stage"], r["history_frames"]))
        pm = r["timing"]["median_ms"]
        name = PEERS.get(r["peer"], r["peer"])
        if f is None:
            lines.append(f"| {r['stage']} | {r['history_frames']} | (not in fastslow's report) "
                         f"| {name} | {pm:.3f} | | |")
            continue
        fm = f["timing"]["median_ms"]
        floor = max(f["bytes_floor_ms"], f["flops_floor_ms"])
        kind = "bytes" if f["bytes_floor_ms"] >= f["flops_floor_ms"] else "FLOPs"
        lines.append(f"| {r['stage']} | {r['history_frames']} | {fm:.3f} | {name} | {pm:.3f} "
                     f"| {pm / fm:.2f}x | {floor:.3f} ({kind}) |")
    if not rows:
        lines.append("| (the peers' report has no stage) | | | | | | |")

    skipped = peers.get("skipped", [])
    if skipped:
        lines += ["", "Not measured:", ""]
        for s in skipped:
            h = "" if s.get("history_frames") is None else f" (history {s['history_frames']})"
            lines.append(f"- {s['stage']}, {PEERS.get(s['peer'], s['peer'])}{h}: {s['reason']}")
    bad = [c for c in peers.get("checks", []) if not c.get("ok")]
    checks = peers.get("checks", [])
    if checks:
        worst = max(c["rel_l2"] for c in checks)
        lines += ["", f"Peers' own checks (each peer's output against the eager HF prefill of the "
                      f"same tokens): {len(checks) - len(bad)} of {len(checks)} within "
                      f"{checks[0]['tol']:.0e}, worst relative L2 {worst:.2e}."]
        for c in bad:
            lines.append(f"- NOT WITHIN: {c['what']}: {c['rel_l2']:.3e}")
    a = peers.get("agreement")
    if a and "error" in a:
        lines += ["", f"Agreement with fastslow: not checked ({a['error']})."]
    elif a:
        lines += [
            "",
            f"Agreement with fastslow on {a['input']} (peer in {a['peer_dtype']}): hidden states "
            f"relative L2 {a['hidden_rel_l2']:.2e}; `waypoints_predictor` max difference "
            f"{a['heads_waypoints_max_mm']:.4f} mm; expert waypoints over {a['expert_ticks']} "
            f"ticks relative L2 {a['expert_waypoints_rel_l2']:.2e}, max difference "
            f"{a['expert_waypoints_max_mm']:.4f} mm; "
            + ("within" if a.get("ok") else "NOT within") + f" {a.get('tolerances')}.",
        ]
    if not peers.get("finished"):
        lines += ["", "The peers' run did not finish: the rows above are what it measured."]
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fastslow_json")
    ap.add_argument("peers_json")
    ap.add_argument("--out", help="also write the table here")
    args = ap.parse_args()
    fs = load(args.fastslow_json, "fastslow's bench report")
    peers = load(args.peers_json, "the peers' report")
    if "stages" not in fs or "copy_gbps" not in fs:
        sys.exit(f"error: {args.fastslow_json} is not a `fastslow bench --json` report")
    md = table(fs, peers)
    sys.stdout.write(md)
    if args.out:
        with open(args.out, "w") as f:
            f.write(md)


if __name__ == "__main__":
    main()
