#!/usr/bin/env python3
"""What a user would run instead of fastslow, measured on the same checkpoint.

Peers (benches/peers/README.md says what each one is):

    prefill / rebuild   HF transformers LlamaModel (fp16, sdpa), eager, fresh DynamicCache
    append (1 frame)    the same, 4 tokens after the history with past_key_values
                        (DynamicCache restored to the history before every run);
                        StaticCache eager; StaticCache captured in a CUDA graph;
                        torch.compile(mode="reduce-overhead") on a StaticCache
    expert tick         the PyTorch action expert of tests/fixtures/torch_reference.py
                        (DESIGN.md 2) on the cache the HF prefill produced, eager and
                        replayed from a CUDA graph

Inputs are the ones `fastslow bench` builds (engine/src/bench.rs): 40 instruction tokens
`1 + (i * 7919) % (vocab - 1)`, frames and the expert state drawn from fastslow's
SplitMix64 `Rng::new(7)` (ported below), history h = h frames of 4 tokens.

Usage (from the repository root):

    peers.py bench --model DIR --out peers.json [--device cuda|cpu] [--history 10,20,40,100]
                   [--runs 100] [--warmup 10] [--budget-s 200] [--agree WORK]
    peers.py inputs --model DIR --work WORK [--ticks 40]
        writes WORK/agree_input.safetensors: one prefill input and replay episode
    peers.py agree --model DIR --work WORK [--device ...]
        compares WORK/fastslow_prefill.safetensors (`fastslow prefill`) and
        WORK/fastslow_replay.safetensors (`fastslow replay --k 1 --end-threshold 1`)
        with the peer on the same input (also done by `bench --agree WORK`)

On the CPU (`--device cpu`) the peer computes in float32 (fp16 matmuls on the CPU are
slow and not what fastslow's CPU reference does, which is f32); on CUDA in fp16.
Timing: torch.cuda.Event around each run (synchronised after each), after warm-up;
median, p90, p99 as `fastslow bench` computes them. Exits 0 when the measurements ran;
a peer that cannot run here is listed under "skipped" with the reason.
"""

import time

T0 = time.monotonic()  # the --budget-s clock starts before torch is imported

import argparse  # noqa: E402
import inspect  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "tests", "fixtures"))

import transformers  # noqa: E402
from safetensors.numpy import save_file as np_save_file  # noqa: E402
from safetensors.torch import load_file  # noqa: E402
from transformers import LlamaModel  # noqa: E402
from transformers.utils import logging as hf_logging  # noqa: E402

from torch_reference import (  # noqa: E402
    CACHE_KW,
    build_embeds,
    cache_kv,
    lmdrive_heads,
    load_expert,
    load_heads,
)

hf_logging.set_verbosity_error()
hf_logging.disable_progress_bar()

FWD_PARAMS = inspect.signature(LlamaModel.forward).parameters
HAS_CACHE_POSITION = "cache_position" in FWD_PARAMS  # transformers 4.x


def log(msg):
    print(f"[peers {time.monotonic() - T0:6.1f} s] {msg}", flush=True)


# --------------------------------------------------------------------------------------
# fastslow's inputs (engine/src/bench.rs, engine/src/synth.rs)
# --------------------------------------------------------------------------------------

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


class SplitMix:
    """fastslow's `synth::Rng` (SplitMix64): `vec(n, std)` gives the same f32 values."""

    def __init__(self, seed):
        self.state = np.uint64(seed) ^ _GOLDEN

    def vec(self, n, std):
        k = np.arange(1, n + 1, dtype=np.uint64)
        with np.errstate(over="ignore"):
            z = self.state + k * _GOLDEN
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
            self.state = self.state + np.uint64(n) * _GOLDEN
        sym = (z >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)
        sym = sym * np.float32(2.0) - np.float32(1.0)
        return (sym * np.float32(std)) * np.sqrt(np.float32(3.0))


def bench_inputs(vocab, hidden, n_visual, state_dim, instruction_tokens, max_h):
    """(instruction ids, frames [max_h + 1, n_visual, hidden], state) as `fastslow bench`."""
    instruction = [1 + (i * 7919) % (vocab - 1) for i in range(instruction_tokens)]
    rng = SplitMix(7)
    frames = np.stack([rng.vec(n_visual * hidden, 1.0).reshape(n_visual, hidden)
                       for _ in range(max_h + 1)])
    state = rng.vec(state_dim, 1.0)
    return np.array(instruction, dtype=np.int64), frames, state


# --------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------


def summarize(samples):
    """Median, p90, p99 exactly as fastslow's `Timing::of`."""
    s = sorted(samples)

    def at(q):
        return s[int(round((len(s) - 1) * q))]

    return {"median_ms": at(0.5), "p90_ms": at(0.9), "p99_ms": at(0.99), "runs": len(s)}


class Timer:
    def __init__(self, device):
        self.cuda = device.type == "cuda"

    def sync(self):
        if self.cuda:
            torch.cuda.synchronize()

    def measure(self, fn, warmup, runs, reset=None):
        """ms of `fn()` over `runs` runs after `warmup`; `reset()` runs untimed before each."""
        for _ in range(warmup):
            if reset:
                reset()
            fn()
        self.sync()
        samples = []
        if self.cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        for _ in range(runs):
            if reset:
                reset()
                self.sync()
            if self.cuda:
                start.record()
                fn()
                end.record()
                end.synchronize()
                samples.append(start.elapsed_time(end))
            else:
                t = time.perf_counter()
                fn()
                samples.append((time.perf_counter() - t) * 1e3)
        return summarize(samples)


class Watchdog:
    """Ends the process (exit 0) if `finish()` is not called within `seconds`, after
    `on_timeout()` has recorded why: a torch.compile stuck in Inductor cannot be interrupted
    from Python, and it is the last thing the bench runs."""

    def __init__(self, seconds, on_timeout):
        self.lock, self.done, self.on_timeout = threading.Lock(), False, on_timeout
        self.timer = threading.Timer(max(1.0, seconds), self._fire)
        self.timer.daemon = True
        self.timer.start()

    def _fire(self):
        with self.lock:
            if self.done:
                return
            self.on_timeout()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)

    def finish(self):
        with self.lock:
            self.done = True
            self.timer.cancel()


def rel_l2(a, b):
    a, b = a.double().flatten(), b.double().flatten()
    return ((a - b).norm() / b.norm()).item()


# --------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------


def load_backbone(d, dtype, device):
    """LlamaModel.from_pretrained on the checkpoint directory (sdpa attention)."""
    major, minor = (int(x) for x in transformers.__version__.split(".")[:2])
    dkw = "dtype" if (major, minor) >= (4, 56) else "torch_dtype"
    kwargs = {dkw: dtype, "attn_implementation": "sdpa", "local_files_only": True}
    model = None
    if device.type == "cuda":
        try:
            model = LlamaModel.from_pretrained(d, device_map=str(device), **kwargs)
        except Exception as e:  # noqa: BLE001 (device_map needs accelerate on some versions)
            log(f"from_pretrained(device_map=cuda) raised {type(e).__name__}: {e}; loading on the CPU")
    if model is None:
        model = LlamaModel.from_pretrained(d, **kwargs)
    model = model.to(device=device, dtype=dtype).eval()
    return model


def device_info(device):
    info = {"device": str(device), "torch": torch.__version__,
            "transformers": transformers.__version__}
    if device.type == "cuda":
        info["card"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
        try:
            drv = subprocess.run(
                ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                capture_output=True, text=True, timeout=20).stdout.strip().splitlines()
            info["driver"] = drv[0] if drv else None
        except Exception:  # noqa: BLE001
            info["driver"] = None
    else:
        info["card"] = "CPU"
        info["threads"] = torch.get_num_threads()
    return info


# --------------------------------------------------------------------------------------
# The HF cache: restore a DynamicCache to the history; a StaticCache
# --------------------------------------------------------------------------------------


def cache_layers(cache, n_layers):
    return [cache_kv(cache, i) for i in range(n_layers)]


def dynamic_restore(cache, saved):
    """Puts back the per-layer tensors of the history (an append concatenates new ones)."""
    if hasattr(cache, "layers"):
        for layer, (k, v) in zip(cache.layers, saved):
            layer.keys, layer.values = k, v
    elif hasattr(cache, "key_cache"):
        for i, (k, v) in enumerate(saved):
            cache.key_cache[i], cache.value_cache[i] = k, v
    else:
        raise RuntimeError(f"do not know how to restore a {type(cache).__name__}")
    if hasattr(cache, "_seen_tokens"):
        cache._seen_tokens = saved[0][0].shape[-2]


def make_static_cache(model, capacity, device, dtype):
    from transformers import StaticCache

    params = inspect.signature(StaticCache.__init__).parameters
    kw = {"config": model.config, "max_cache_len": capacity}
    for name, val in (("max_batch_size", 1), ("batch_size", 1), ("device", device), ("dtype", dtype)):
        if name in params:
            kw[name] = val
    return StaticCache(**kw)


def static_set_length(cache, n):
    """Next write at position n (transformers 5: each layer's cumulative_length)."""
    for layer in getattr(cache, "layers", []):
        cl = getattr(layer, "cumulative_length", None)
        if isinstance(cl, torch.Tensor):
            cl.fill_(n)


class Peer:
    """The HF backbone and the PyTorch expert on one device."""

    def __init__(self, model_dir, device, dtype):
        self.device, self.dtype = device, dtype
        t = time.monotonic()
        self.model = load_backbone(model_dir, dtype, device)
        self.expert, self.ecfg = load_expert(os.path.join(model_dir, "expert.safetensors"),
                                             dtype=dtype, device=device, split_cache=True)
        self.heads = load_heads(model_dir, dtype=torch.float32, device=device)
        self.load_s = time.monotonic() - t
        c = self.model.config
        self.layers, self.hidden, self.vocab = c.num_hidden_layers, c.hidden_size, c.vocab_size
        self.nv = self.ecfg["n_visual"]

    def forward(self, embeds, start, cache=None, **extra):
        n = embeds.shape[1]
        pos = torch.arange(start, start + n, device=self.device).unsqueeze(0)
        kwargs = {CACHE_KW: cache} if cache is not None else {}
        if HAS_CACHE_POSITION:
            kwargs["cache_position"] = pos[0]
        out = self.model(inputs_embeds=embeds, position_ids=pos, use_cache=True, **kwargs, **extra)
        new_cache = getattr(out, "cache", None)
        if new_cache is None:
            new_cache = out.past_key_values
        return out.last_hidden_state, new_cache

    def embeds(self, instruction, frames):
        return build_embeds(self.model, torch.as_tensor(instruction),
                            torch.as_tensor(frames).to(self.device))


# --------------------------------------------------------------------------------------
# bench
# --------------------------------------------------------------------------------------


class Results:
    def __init__(self, path, meta):
        self.path, self.doc = path, dict(meta)
        self.doc.update({"stages": [], "skipped": [], "checks": []})

    def add(self, stage, h, peer, timing, note=None):
        row = {"stage": stage, "history_frames": h, "peer": peer, "timing": timing}
        if note:
            row["note"] = note
        self.doc["stages"].append(row)
        log(f"{stage:<18} h {h:>3}  {peer:<34} median {timing['median_ms']:9.3f} ms  "
            f"p90 {timing['p90_ms']:9.3f}  p99 {timing['p99_ms']:9.3f}  ({timing['runs']} runs)")
        self.save()

    def skip(self, stage, peer, reason, h=None):
        self.doc["skipped"].append({"stage": stage, "peer": peer, "history_frames": h,
                                    "reason": reason})
        log(f"SKIPPED {stage} / {peer}{'' if h is None else f' (h {h})'}: {reason}")
        self.save()

    def check(self, what, value, tol):
        ok = bool(value <= tol)
        self.doc["checks"].append({"what": what, "rel_l2": value, "tol": tol, "ok": ok})
        log(f"check {what}: rel L2 {value:.3e} (tol {tol:.0e}) {'ok' if ok else 'FAIL'}")
        self.save()
        return ok

    def save(self):
        self.doc["elapsed_s"] = round(time.monotonic() - T0, 1)
        if self.path:
            tmp = self.path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(self.doc, f, indent=2)
            os.replace(tmp, self.path)


def capture_graph(fn, reset=None):
    """A CUDA graph of fn() (warm-up on a side stream first); returns (graph, output)."""
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(3):
            if reset:
                reset()
            fn()
    torch.cuda.current_stream().wait_stream(s)
    if reset:
        reset()
    torch.cuda.synchronize()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = fn()
    torch.cuda.synchronize()
    return g, out


def run_bench(args):
    device = torch.device(args.device)
    dtype = torch.float16 if device.type == "cuda" else torch.float32
    if args.threads:
        torch.set_num_threads(args.threads)
    histories = [int(x) for x in args.history.split(",")]
    deadline = T0 + args.budget_s
    left = lambda: deadline - time.monotonic()  # noqa: E731
    timer = Timer(device)

    log(f"loading {args.model} ({dtype}, {device})")
    peer = Peer(args.model, device, dtype)
    log(f"loaded in {peer.load_s:.1f} s: {peer.layers} layers, hidden {peer.hidden}")
    res = Results(args.out, {
        "tool": "benches/peers/peers.py", **device_info(device), "dtype": str(dtype).split(".")[-1],
        "attn_implementation": peer.model.config._attn_implementation, "model": args.model,
        "instruction_tokens": args.instruction_tokens, "warmup": args.warmup,
        "runs": args.runs, "budget_s": args.budget_s, "load_s": round(peer.load_s, 1),
    })
    torch.set_grad_enabled(False)

    if args.agree:
        try:
            res.doc["agreement"] = agree(peer, args.work_or_agree)
        except Exception as e:  # noqa: BLE001
            res.doc["agreement"] = {"error": f"{type(e).__name__}: {e}"}
            log(f"agreement check failed to run: {type(e).__name__}: {e}")
        res.save()

    max_h = max(histories)
    instr, frames_np, state_np = bench_inputs(peer.vocab, peer.hidden, peer.nv,
                                              peer.ecfg["state_dim"], args.instruction_tokens,
                                              max_h)
    frames = torch.from_numpy(frames_np).to(device=device, dtype=dtype)
    state = torch.from_numpy(state_np).to(device=device, dtype=dtype)
    all_embeds = peer.embeds(instr, frames_np)  # [1, 40 + 4 (max_h + 1), hidden]
    ni = args.instruction_tokens

    def hist_len(h):
        return ni + peer.nv * h

    # ---- eager: prefill, append on a DynamicCache, the expert -------------------------------
    def spent(stage, name, h):
        if left() > 0:
            return False
        res.skip(stage, name, f"the {args.budget_s:.0f} s budget is spent", h)
        return True

    saved_caches = {}
    for h in histories:
        if spent("prefill / append / expert", "eager", h):
            break
        n = hist_len(h)
        emb = all_embeds[:, :n].contiguous()
        t = timer.measure(lambda: peer.forward(emb, 0), min(args.warmup, 3), args.runs)
        res.add("prefill / rebuild", h, "hf-eager", t)

        hid_hist, cache = peer.forward(emb, 0)
        saved = cache_layers(cache, peer.layers)
        frame = all_embeds[:, n:n + peer.nv].contiguous()
        t = timer.measure(lambda: peer.forward(frame, n, cache), args.warmup, args.runs,
                          reset=lambda: dynamic_restore(cache, saved))
        res.add("append (1 frame)", h, "hf-eager", t)
        # The append against the monolithic prefill of history + frame (same function).
        dynamic_restore(cache, saved)
        hid_app, _ = peer.forward(frame, n, cache)
        hid_full, _ = peer.forward(all_embeds[:, :n + peer.nv].contiguous(), 0)
        res.check(f"append h {h}: hf-eager append vs prefill of history + frame (hidden)",
                  rel_l2(hid_app[0], hid_full[0, n:]), args.tol)
        dynamic_restore(cache, saved)

        ks, vs = [k for k, _ in saved], [v for _, v in saved]
        t = timer.measure(lambda: peer.expert(state, frames[h], ks, vs, n), args.warmup, args.runs)
        res.add("expert tick", h, "torch-eager", t)
        saved_caches[h] = (ks, vs)
        del hid_hist, hid_app, hid_full

    # ---- the expert replayed from a CUDA graph (one graph per history: n_visible is baked in)
    for h in saved_caches:
        if device.type != "cuda":
            res.skip("expert tick", "torch-cudagraph", "no CUDA device")
            break
        if spent("expert tick", "torch-cudagraph", h):
            break
        n = hist_len(h)
        ks, vs = saved_caches[h]
        try:
            sbuf, fbuf = state.clone(), frames[h].clone()
            g, out = capture_graph(lambda: peer.expert(sbuf, fbuf, ks, vs, n))
            t = timer.measure(g.replay, args.warmup, args.runs)
            res.add("expert tick", h, "torch-cudagraph", t)
            ref = peer.expert(state, frames[h], ks, vs, n)
            res.check(f"expert h {h}: cudagraph vs eager (waypoints)", rel_l2(out, ref), args.tol)
            del g
        except Exception as e:  # noqa: BLE001
            res.skip("expert tick", "torch-cudagraph", f"{type(e).__name__}: {e}", h)
            break
    saved_caches.clear()

    # ---- append on a StaticCache: eager, then captured in a CUDA graph ----------------------
    capacity = ni + (max_h + 2) * peer.nv
    try:
        scache = make_static_cache(peer.model, capacity, device, dtype)
    except Exception as e:  # noqa: BLE001
        scache = None
        res.skip("append (1 frame)", "hf-static-*", f"StaticCache: {type(e).__name__}: {e}")
    graph_ok = device.type == "cuda"
    if device.type != "cuda":
        res.skip("append (1 frame)", "hf-static-cudagraph", "no CUDA device")
    for h in histories if scache is not None else []:
        if spent("append (1 frame)", "hf-static-*", h):
            break
        n = hist_len(h)
        try:
            static_set_length(scache, 0)
            peer.forward(all_embeds[:, :n].contiguous(), 0, scache)  # the history, eager
            ebuf = all_embeds[:, n:n + peer.nv].clone()
            fn = lambda: peer.forward(ebuf, n, scache)[0]  # noqa: E731
            reset = lambda: static_set_length(scache, n)  # noqa: E731
            t = timer.measure(fn, args.warmup, args.runs, reset=reset)
            res.add("append (1 frame)", h, "hf-static-eager", t,
                    note=f"StaticCache of {capacity} positions")
            reset()
            hid_static = fn().clone()
            hid_full, _ = peer.forward(all_embeds[:, :n + peer.nv].contiguous(), 0)
            res.check(f"append h {h}: hf-static-eager vs prefill of history + frame (hidden)",
                      rel_l2(hid_static[0], hid_full[0, n:]), args.tol)
        except Exception as e:  # noqa: BLE001
            res.skip("append (1 frame)", "hf-static-eager", f"{type(e).__name__}: {e}", h)
            break
        # The graph's function: the same append with an explicit 4-D mask (key j visible to
        # the query at position n + i iff j <= n + i). transformers' own mask for a
        # StaticCache reads the cache's length tensor on the host (a sync), which a CUDA
        # graph cannot capture; a 4-D mask is passed through as it is.
        mask = (torch.arange(capacity, device=device)[None, :]
                <= torch.arange(n, n + peer.nv, device=device)[:, None])[None, None]
        fn_g = lambda: peer.forward(ebuf, n, scache, attention_mask=mask)[0]  # noqa: E731
        if not graph_ok:
            if device.type != "cuda" and h == histories[0]:
                reset()
                res.check(f"append h {h}: hf-static with the CUDA graph's explicit mask, run "
                          f"eagerly, vs prefill of history + frame (hidden)",
                          rel_l2(fn_g()[0], hid_full[0, n:]), args.tol)
            continue
        try:
            g, out = capture_graph(fn_g, reset)
            t = timer.measure(g.replay, args.warmup, args.runs, reset=reset)
            res.add("append (1 frame)", h, "hf-static-cudagraph", t,
                    note=f"StaticCache of {capacity} positions, explicit 4-D mask, one CUDA graph")
            reset()
            g.replay()
            torch.cuda.synchronize()
            res.check(f"append h {h}: hf-static-cudagraph vs prefill of history + frame (hidden)",
                      rel_l2(out[0], hid_full[0, n:]), args.tol)
            del g, out
        except Exception as e:  # noqa: BLE001
            res.skip("append (1 frame)", "hf-static-cudagraph", f"{type(e).__name__}: {e}", h)
            graph_ok = False

    # ---- torch.compile(mode="reduce-overhead") on the StaticCache append ---------------------
    if scache is None:
        pass
    elif args.compile == "off":
        res.skip("append (1 frame)", "hf-compile", "--compile off")
    elif device.type != "cuda" and args.compile != "on":
        res.skip("append (1 frame)", "hf-compile", "not on the CPU unless --compile on")
    elif left() < args.compile_min_s:
        res.skip("append (1 frame)", "hf-compile",
                 f"{left():.0f} s of the {args.budget_s:.0f} s budget left, torch.compile is "
                 f"given at least {args.compile_min_s:.0f} s (--compile-min-s)")
    else:
        run_compiled(args, peer, res, timer, scache, capacity, all_embeds, histories, hist_len,
                     left)

    res.doc["finished"] = True
    res.save()
    log(f"wrote {args.out}")


def run_compiled(args, peer, res, timer, scache, scache_len, all_embeds, histories, hist_len,
                 left):
    mode = "reduce-overhead" if peer.device.type == "cuda" else "default"
    name = f"hf-compile-{mode}"
    compiled = torch.compile(peer.model.forward, mode=mode, dynamic=False)
    nv = peer.nv
    ebuf = all_embeds[:, hist_len(histories[0]):hist_len(histories[0]) + nv].clone()
    pos = torch.zeros(1, nv, dtype=torch.long, device=peer.device)

    def fn():
        kwargs = {CACHE_KW: scache}
        if HAS_CACHE_POSITION:
            kwargs["cache_position"] = pos[0]
        return compiled(inputs_embeds=ebuf, position_ids=pos, use_cache=True,
                        **kwargs).last_hidden_state

    t_start = time.monotonic()
    limit = left() - 5

    def on_timeout():
        res.skip("append (1 frame)", name,
                 f"torch.compile({mode}) did not finish within the {limit:.0f} s left of the "
                 f"{args.budget_s:.0f} s budget (--budget-s); the process stopped there")
        res.doc["finished"] = True
        res.save()

    dog = Watchdog(limit, on_timeout)
    try:
        for h in histories:
            n = hist_len(h)
            if left() < 5:
                res.skip("append (1 frame)", name, f"budget spent ({left():.0f} s left)", h)
                break
            static_set_length(scache, 0)
            peer.forward(all_embeds[:, :n].contiguous(), 0, scache)  # history, eager
            ebuf.copy_(all_embeds[:, n:n + nv])
            pos.copy_(torch.arange(n, n + nv, device=peer.device).unsqueeze(0))
            reset = lambda: static_set_length(scache, n)  # noqa: E731
            if h == histories[0]:
                for _ in range(3):  # compile, then (CUDA) the cudagraph-tree recording
                    reset()
                    fn()
                timer.sync()
                res.doc["compile_s"] = round(time.monotonic() - t_start, 1)
                log(f"torch.compile({mode}) ready in {res.doc['compile_s']} s")
            t = timer.measure(fn, args.warmup, args.runs, reset=reset)
            res.add("append (1 frame)", h, name, t,
                    note=f"StaticCache of {scache_len} positions, mode={mode}")
            reset()
            out = fn().clone()
            hid_full, _ = peer.forward(all_embeds[:, :n + nv].contiguous(), 0)
            res.check(f"append h {h}: {name} vs prefill of history + frame (hidden)",
                      rel_l2(out[0], hid_full[0, n:]), args.tol)
    except Exception as e:  # noqa: BLE001
        res.skip("append (1 frame)", name, f"{type(e).__name__}: {str(e)[:400]}")
    finally:
        dog.finish()


# --------------------------------------------------------------------------------------
# Numerical agreement with fastslow
# --------------------------------------------------------------------------------------

AGREE_INPUT = "agree_input.safetensors"
FS_PREFILL = "fastslow_prefill.safetensors"
FS_REPLAY = "fastslow_replay.safetensors"


def read_config(model_dir):
    with open(os.path.join(model_dir, "config.json")) as f:
        c = json.load(f)
    with open(os.path.join(model_dir, "expert.safetensors"), "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    e = json.loads(header["__metadata__"]["fastslow.expert"])
    return c, e


def make_inputs(args):
    """One file that is both a `fastslow prefill --input` and a `fastslow replay --episode`."""
    c, e = read_config(args.model)
    os.makedirs(args.work, exist_ok=True)
    rng = np.random.default_rng(5)
    ticks, hidden, nv = args.ticks, c["hidden_size"], e["n_visual"]
    instruction = [1 + (i * 7919) % (c["vocab_size"] - 1) for i in range(args.instruction_tokens)]
    prev = np.stack([np.stack([np.linspace(1, 5, 5), 0.1 * np.sin(np.arange(5) + t)], -1)
                     for t in range(ticks)]).astype(np.float32)
    tensors = {
        "instruction": np.array(instruction, dtype=np.int32),
        "frames": rng.standard_normal((ticks, nv, hidden)).astype(np.float16),
        "speed": (4.0 + rng.random(ticks)).astype(np.float32),
        "target": np.stack([20.0 - 0.1 * np.arange(ticks), rng.standard_normal(ticks)], -1)
        .astype(np.float32),
        "control": np.stack([0.1 * rng.standard_normal(ticks), np.full(ticks, 0.4),
                             np.zeros(ticks)], -1).astype(np.float32),
        "prev_waypoints": prev,
    }
    path = os.path.join(args.work, AGREE_INPUT)
    np_save_file(tensors, path)
    log(f"wrote {path}: {len(instruction)} instruction tokens, {ticks} frames/ticks of {nv} x {hidden}")


def agree(peer, work):
    """Peer vs fastslow on WORK's input: hidden states, LMDrive heads, expert waypoints."""
    inp = load_file(os.path.join(work, AGREE_INPUT))
    fs_pre = load_file(os.path.join(work, FS_PREFILL))
    fs_rep = load_file(os.path.join(work, FS_REPLAY))
    instr, frames = inp["instruction"], inp["frames"]
    ticks, nv = frames.shape[0], peer.nv
    ni = instr.shape[0]
    with torch.no_grad():
        emb = peer.embeds(instr, frames)
        hidden, cache = peer.forward(emb, 0)
        hidden = hidden[0]
        rows = torch.tensor([ni + nv * (f + 1) - 1 for f in range(ticks)], device=peer.device)
        wp, end = lmdrive_heads(peer.heads, hidden[rows].float())
        kv = cache_layers(cache, peer.layers)
        ks, vs = [k for k, _ in kv], [v for _, v in kv]
        expert_wp = []
        for t in range(ticks):
            s = torch.cat([inp["prev_waypoints"][t].flatten(), inp["control"][t],
                           inp["speed"][t:t + 1], inp["target"][t]]).to(peer.device)
            expert_wp.append(peer.expert(s, frames[t].to(peer.device), ks, vs, ni + nv * (t + 1)))
        expert_wp = torch.stack(expert_wp).float().cpu()
    hidden, wp, end = hidden.float().cpu(), wp.cpu(), end.cpu()

    fs_h = fs_pre["hidden"]
    per_row = ((fs_h.double() - hidden.double()).norm(dim=1) / hidden.double().norm(dim=1))
    out = {
        "input": f"{ni} instruction tokens + {ticks} frames ({emb.shape[1]} positions)",
        "peer_dtype": str(peer.dtype).split(".")[-1],
        "hidden_rel_l2": rel_l2(fs_h, hidden),
        "hidden_worst_row_rel_l2": per_row.max().item(),
        "hidden_max_abs": (fs_h - hidden).abs().max().item(),
        "heads_waypoints_rel_l2": rel_l2(fs_pre["waypoints"], wp),
        "heads_waypoints_max_mm": 1e3 * (fs_pre["waypoints"] - wp).abs().max().item(),
        "end_logits_rel_l2": rel_l2(fs_pre["end_logits"], end),
        "expert_waypoints_rel_l2": rel_l2(fs_rep["waypoints"], expert_wp),
        "expert_waypoints_max_mm": 1e3 * (fs_rep["waypoints"] - expert_wp).abs().max().item(),
        "expert_ticks": ticks,
    }
    # The replay must have had the schedule assumed here: tick 0 a rebuild, then one append
    # per tick (k 1), the expert seeing every frame up to the current one.
    vis = fs_rep["visible_frames"].tolist()
    app = fs_rep["appended"].tolist()
    out["replay_schedule_as_assumed"] = (vis == list(range(1, ticks + 1))
                                         and app == [2] + [1] * (ticks - 1))
    fp32 = peer.dtype == torch.float32
    tol = {"hidden_rel_l2": 1e-5 if fp32 else 5e-3,
           "expert_waypoints_max_mm": 0.01 if fp32 else 5.0,
           "heads_waypoints_max_mm": 0.01 if fp32 else 5.0}
    out["tolerances"] = tol
    out["ok"] = bool(out["replay_schedule_as_assumed"]
                     and all(out[k] <= v for k, v in tol.items()))
    print(f"agreement, fastslow vs peer ({out['peer_dtype']}) on {out['input']}:")
    print(f"  hidden states: relative L2 {out['hidden_rel_l2']:.3e} (worst row "
          f"{out['hidden_worst_row_rel_l2']:.3e}, max abs {out['hidden_max_abs']:.3e})")
    print(f"  LMDrive waypoints_predictor at each frame: relative L2 "
          f"{out['heads_waypoints_rel_l2']:.3e}, max difference {out['heads_waypoints_max_mm']:.4f} mm; "
          f"end_predictor logits relative L2 {out['end_logits_rel_l2']:.3e}")
    print(f"  expert waypoints over {ticks} ticks (replay --k 1, cache up to the current frame): "
          f"relative L2 {out['expert_waypoints_rel_l2']:.3e}, max difference "
          f"{out['expert_waypoints_max_mm']:.4f} mm")
    print(f"  replay schedule as assumed (rebuild, then one append per tick): "
          f"{out['replay_schedule_as_assumed']}")
    print(f"  {'OK' if out['ok'] else 'NOT WITHIN'} tolerances {tol}", flush=True)
    return out


def run_agree(args):
    device = torch.device(args.device)
    dtype = torch.float16 if device.type == "cuda" else torch.float32
    torch.set_grad_enabled(False)
    peer = Peer(args.model, device, dtype)
    out = agree(peer, args.work)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)
    sys.exit(0 if out["ok"] else 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    default_dev = "cuda" if torch.cuda.is_available() else "cpu"

    b = sub.add_parser("bench", help="time the peers, write a JSON")
    b.add_argument("--model", required=True, help="fastslow checkpoint directory")
    b.add_argument("--out", required=True, help="JSON to write")
    b.add_argument("--device", default=default_dev)
    b.add_argument("--history", default="10,20,40,100", help="frames, comma-separated")
    b.add_argument("--instruction-tokens", type=int, default=40)
    b.add_argument("--runs", type=int, default=None, help="100 on CUDA, 10 on the CPU")
    b.add_argument("--warmup", type=int, default=None, help="10 on CUDA, 2 on the CPU")
    b.add_argument("--budget-s", type=float, default=240.0,
                   help="wall-clock budget from process start; torch.compile only runs if "
                        "--compile-min-s of it is left, and is abandoned when it is spent")
    b.add_argument("--compile", choices=["auto", "on", "off"], default="auto",
                   help="auto: on CUDA when the budget allows; on: also on the CPU")
    b.add_argument("--compile-min-s", type=float, default=90.0)
    b.add_argument("--tol", type=float, default=None,
                   help="relative L2 bound of the internal checks (5e-3 fp16, 1e-5 fp32)")
    b.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: 1 with --device cpu, where a shared "
                        "machine's spinning OpenMP threads distort the times; else torch's)")
    b.add_argument("--agree", metavar="WORK", default=None,
                   help="also compare with fastslow's outputs in WORK (see `agree`)")

    i = sub.add_parser("inputs", help="write WORK/agree_input.safetensors")
    i.add_argument("--model", required=True)
    i.add_argument("--work", required=True)
    i.add_argument("--ticks", type=int, default=40)
    i.add_argument("--instruction-tokens", type=int, default=40)

    a = sub.add_parser("agree", help="compare fastslow's prefill and replay with the peer")
    a.add_argument("--model", required=True)
    a.add_argument("--work", required=True)
    a.add_argument("--device", default=default_dev)
    a.add_argument("--out", default=None, help="also write the numbers as JSON")

    args = ap.parse_args()
    if args.cmd == "inputs":
        make_inputs(args)
    elif args.cmd == "agree":
        run_agree(args)
    else:
        cuda = args.device.startswith("cuda")
        if args.runs is None:
            args.runs = 100 if cuda else 10
        if args.warmup is None:
            args.warmup = 10 if cuda else 2
        if args.tol is None:
            args.tol = 5e-3 if cuda else 1e-5
        if args.threads is None and not cuda:
            args.threads = 1
        args.work_or_agree = args.agree
        run_bench(args)


if __name__ == "__main__":
    main()
