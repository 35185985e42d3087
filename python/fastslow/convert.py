"""LMDrive's released checkpoint and its base LLaMA as a fastslow checkpoint.

    python -m fastslow.convert --lmdrive CKPT.pth --llm HF_DIR --out DIR
        [--expert EXPERT.safetensors] [--dtype f16|bf16|f32] [--vocab-size 32001]
        [--shard-size 4GB] [--seed 0] [--trust-pickle] [--force]

Inputs:

- ``CKPT.pth``: LMDrive's checkpoint (``llava-v1.5-checkpoint.pth`` and the
  like), a torch pickle in fp32 holding its trainable parts under ``"model"``:
  ``waypoints_predictor.*`` and ``end_predictor.*`` (the LMDrive heads),
  ``Qformer.*``, ``query_tokens``, ``ln_vision.*`` and ``llm_proj.*``. It does
  not hold the frozen LLM.
- ``HF_DIR``: the base Hugging Face LLaMA, Vicuna or LLaVA directory:
  ``config.json`` and ``model.safetensors`` / ``pytorch_model.bin``, sharded
  (with their ``*.index.json``) or not, in F32, F16 or BF16.

Output ``DIR`` (created whole or not at all):

- ``config.json``: the LLaMA config, with ``vocab_size`` 32001 (LMDrive adds
  ``[PAD]`` and resizes the embedding; the new row, which LMDrive initialises
  at random and never saves nor attends to, is the mean of the others here)
  and ``rope_theta`` 10000 (LMDrive's LLaMA code hard-codes it).
- ``model.safetensors`` (or ``model-0000i-of-0000n.safetensors`` and the
  index): the backbone in ``LlamaForCausalLM`` names with the two LMDrive
  heads, in ``--dtype`` (fp16 by default). ``lm_head.weight`` and rotary
  buffers are left out (the engine reads hidden states).
- ``expert.safetensors``: the action expert. LMDrive has none: ``--expert``
  gives a trained one (checked against the backbone); without it a random,
  untrained expert (DESIGN.md geometry, ``--seed``) is written so that the
  checkpoint loads and the ``legacy`` mode (LMDrive's own heads) runs; its
  metadata and ``conversion.json`` say so.
- ``lmdrive.safetensors``: the Q-Former side kept for later use
  (``Qformer.*``, ``query_tokens``, ``ln_vision.*``, ``llm_proj.*``), which
  turns perception features into the visual tokens the engine takes.
- ``conversion.json``: the sources, and every name dropped, unknown or missing.

Every unknown or missing name is reported. Missing backbone tensors or heads,
wrong shapes and values outside the output dtype's range are errors: the
converter then prints every problem and exits with status 2, writing nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys
import tempfile
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple

import numpy as np

from . import _safetensors as st

LMDRIVE_VOCAB = 32001
LMDRIVE_ROPE_THETA = 10000.0
HEADS = {"waypoints_predictor": 10, "end_predictor": 2}
# Trainable LMDrive parts the engine does not run but keeps (the visual-token side).
KEPT_PREFIXES = ("Qformer.", "query_tokens", "ln_vision.", "llm_proj.")
KEPT_GROUPS = {
    "Qformer.*": "Qformer.",
    "query_tokens": "query_tokens",
    "ln_vision.*": "ln_vision.",
    "llm_proj.*": "llm_proj.",
}
EXPERT_METADATA_KEY = "fastslow.expert"
DTYPES = {"f16": "F16", "bf16": "BF16", "f32": "F32"}
FP16_MAX = 65504.0


class ConversionError(Exception):
    """A problem with the inputs; ``problems`` lists every one found."""

    def __init__(self, problems: List[str]):
        super().__init__("\n".join(problems))
        self.problems = problems


def log(msg: str) -> None:
    print(msg, flush=True)


# ----------------------------------------------------------------------------------------
# Sources: a tensor is (name, shape, source dtype, loader returning float32)
# ----------------------------------------------------------------------------------------


class Source:
    def __init__(self, name: str, shape: Tuple[int, ...], dtype: str, load: Callable[[], np.ndarray], origin: str):
        self.name, self.shape, self.dtype, self.load, self.origin = name, tuple(shape), dtype, load, origin


def _torch():
    try:
        import torch  # noqa: PLC0415
    except ImportError:
        raise ConversionError(
            ["torch is needed to read torch pickles (.pth, .bin): pip install torch"]
        ) from None
    return torch


def _torch_load(path: str, trust_pickle: bool) -> Any:
    torch = _torch()
    kwargs: Dict[str, Any] = {"map_location": "cpu"}
    try:
        try:
            return torch.load(path, weights_only=not trust_pickle, mmap=True, **kwargs)
        except RuntimeError as e:
            if "mmap" not in str(e):
                raise
            return torch.load(path, weights_only=not trust_pickle, **kwargs)
    except Exception as e:  # noqa: BLE001 (torch raises many kinds)
        hint = "" if trust_pickle else " (if you trust the file, --trust-pickle loads arbitrary pickles)"
        raise ConversionError([f"{path}: cannot load as a torch checkpoint: {e}{hint}"]) from None


def _torch_dtype_name(t: Any) -> str:
    return str(t.dtype).replace("torch.", "")


def _torch_source(name: str, t: Any, origin: str) -> Source:
    torch = _torch()

    def load() -> np.ndarray:
        return t.detach().to(torch.float32).contiguous().numpy()

    return Source(name, tuple(t.shape), _torch_dtype_name(t), load, origin)


def _safetensors_source(name: str, f: st.SafetensorsFile) -> Source:
    info = f.tensors[name]
    return Source(name, info.shape, info.dtype, lambda: st.to_float32(f.get(name), info.dtype), f.path)


def hf_sources(d: str, trust_pickle: bool) -> Tuple[List[Source], List[str]]:
    """Every tensor of a Hugging Face model directory, and the files read."""
    def shards(index_name: str) -> Optional[List[str]]:
        index = os.path.join(d, index_name)
        if not os.path.exists(index):
            return None
        try:
            with open(index) as f:
                weight_map = json.load(f)["weight_map"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConversionError([f"{index}: not a shard index with a weight_map ({e})"]) from None
        files = sorted(set(weight_map.values()))
        missing = [x for x in files if not os.path.exists(os.path.join(d, x))]
        if missing:
            raise ConversionError([f"{index}: names shard {x}, which is absent" for x in missing])
        return [os.path.join(d, x) for x in files]

    out: List[Source] = []
    files = shards("model.safetensors.index.json")
    if files is None and os.path.exists(os.path.join(d, "model.safetensors")):
        files = [os.path.join(d, "model.safetensors")]
    if files is not None:
        for path in files:
            try:
                f = st.SafetensorsFile(path)
            except (OSError, st.SafetensorsError) as e:
                raise ConversionError([str(e)]) from None
            out.extend(_safetensors_source(n, f) for n in f.tensors)
        return out, files
    files = shards("pytorch_model.bin.index.json")
    if files is None and os.path.exists(os.path.join(d, "pytorch_model.bin")):
        files = [os.path.join(d, "pytorch_model.bin")]
    if files is None:
        raise ConversionError(
            [f"{d}: no model.safetensors(.index.json) nor pytorch_model.bin(.index.json)"]
        )
    for path in files:
        sd = _torch_load(path, trust_pickle)
        if not isinstance(sd, dict):
            raise ConversionError([f"{path}: not a state dict"])
        out.extend(_torch_source(n, t, path) for n, t in sd.items() if hasattr(t, "shape"))
    return out, files


def lmdrive_sources(path: str, trust_pickle: bool) -> List[Source]:
    obj = _torch_load(path, trust_pickle)
    sd = obj.get("model", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict):
        raise ConversionError([f"{path}: expected a dict with a `model` state dict"])
    return [_torch_source(n, t, path) for n, t in sd.items() if hasattr(t, "shape")]


# ----------------------------------------------------------------------------------------
# The backbone config
# ----------------------------------------------------------------------------------------


def read_config(d: str) -> Tuple[Dict[str, Any], Dict[str, Any], List[str]]:
    """(geometry, the config.json to write, notes)."""
    path = os.path.join(d, "config.json")
    try:
        with open(path) as f:
            cfg = json.load(f)
    except (OSError, ValueError) as e:
        raise ConversionError([f"{path}: cannot read the model config ({e})"]) from None
    if not isinstance(cfg, dict):
        raise ConversionError([f"{path}: not a JSON object"])
    problems, notes = [], []
    for key in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "vocab_size"):
        if not isinstance(cfg.get(key), int) or cfg[key] <= 0:
            problems.append(f"{path}: `{key}` is missing or not a positive integer")
    act = cfg.get("hidden_act", "silu")
    if act != "silu":
        problems.append(f"{path}: hidden_act `{act}` is not LLaMA's silu")
    if problems:
        raise ConversionError(problems)
    heads = cfg["num_attention_heads"]
    geo = {
        "hidden": cfg["hidden_size"],
        "ffn": cfg["intermediate_size"],
        "layers": cfg["num_hidden_layers"],
        "heads": heads,
        "kv_heads": cfg.get("num_key_value_heads") or heads,
        "head_dim": cfg.get("head_dim") or cfg["hidden_size"] // heads,
        "vocab": cfg["vocab_size"],
        "eps": float(cfg.get("rms_norm_eps", 1e-6)),
    }
    theta = cfg.get("rope_theta")
    rope_scaling = cfg.get("rope_scaling")
    if isinstance(cfg.get("rope_parameters"), dict):  # transformers 5 spelling
        rp = dict(cfg["rope_parameters"])
        theta = rp.pop("rope_theta", theta)
        if rp.get("rope_type", rp.get("type", "default")) != "default":
            rope_scaling = rp
    if theta is not None and float(theta) != LMDRIVE_ROPE_THETA:
        notes.append(f"rope_theta {theta} -> {LMDRIVE_ROPE_THETA:g} (LMDrive's LLaMA code hard-codes it)")
    out = {
        "architectures": ["LlamaForCausalLM"],
        "model_type": "llama",
        "hidden_act": "silu",
        "hidden_size": geo["hidden"],
        "intermediate_size": geo["ffn"],
        "num_hidden_layers": geo["layers"],
        "num_attention_heads": heads,
        "num_key_value_heads": geo["kv_heads"],
        "head_dim": geo["head_dim"],
        "rms_norm_eps": geo["eps"],
        "rope_theta": LMDRIVE_ROPE_THETA,
        "max_position_embeddings": cfg.get("max_position_embeddings", 2048),
        "vocab_size": geo["vocab"],
        "bos_token_id": cfg.get("bos_token_id", 1),
        "eos_token_id": cfg.get("eos_token_id", 2),
        "tie_word_embeddings": False,
        "attention_bias": False,
        "mlp_bias": False,
    }
    if rope_scaling:
        out["rope_scaling"] = rope_scaling
    return geo, out, notes


def backbone_specs(geo: Dict[str, Any], vocab: int) -> Dict[str, Tuple[int, ...]]:
    h, qw, kvw = geo["hidden"], geo["heads"] * geo["head_dim"], geo["kv_heads"] * geo["head_dim"]
    s: Dict[str, Tuple[int, ...]] = {"model.embed_tokens.weight": (vocab, h)}
    for i in range(geo["layers"]):
        p = f"model.layers.{i}."
        s[p + "input_layernorm.weight"] = (h,)
        s[p + "self_attn.q_proj.weight"] = (qw, h)
        s[p + "self_attn.k_proj.weight"] = (kvw, h)
        s[p + "self_attn.v_proj.weight"] = (kvw, h)
        s[p + "self_attn.o_proj.weight"] = (h, qw)
        s[p + "post_attention_layernorm.weight"] = (h,)
        s[p + "mlp.gate_proj.weight"] = (geo["ffn"], h)
        s[p + "mlp.up_proj.weight"] = (geo["ffn"], h)
        s[p + "mlp.down_proj.weight"] = (h, geo["ffn"])
    s["model.norm.weight"] = (h,)
    return s


def head_specs(hidden: int) -> Dict[str, Tuple[int, ...]]:
    s: Dict[str, Tuple[int, ...]] = {}
    for head, out in HEADS.items():
        s[f"{head}.0.weight"] = (hidden, hidden)
        s[f"{head}.0.bias"] = (hidden,)
        s[f"{head}.2.weight"] = (out, hidden)
        s[f"{head}.2.bias"] = (out,)
    return s


def expert_geometry(geo: Dict[str, Any], d_model: int, d_ff: int) -> Dict[str, Any]:
    # The key order of the engine's ExpertConfig (its metadata JSON).
    return {
        "layers": geo["layers"],
        "d_model": d_model,
        "d_ff": d_ff,
        "heads": geo["heads"],
        "kv_heads": geo["kv_heads"],
        "head_dim": geo["head_dim"],
        "n_waypoints": 5,
        "n_visual": 4,
        "state_dim": 16,
        "rms_norm_eps": 1e-6,
    }


def expert_specs(e: Dict[str, Any], hidden: int) -> Dict[str, Tuple[int, ...]]:
    d, qw, kvw = e["d_model"], e["heads"] * e["head_dim"], e["kv_heads"] * e["head_dim"]
    s: Dict[str, Tuple[int, ...]] = {
        "expert.state_in.0.weight": (d, e["state_dim"]),
        "expert.state_in.0.bias": (d,),
        "expert.state_in.2.weight": (d, d),
        "expert.state_in.2.bias": (d,),
        "expert.visual_in.weight": (d, hidden),
        "expert.visual_in.bias": (d,),
        "expert.queries": (e["n_waypoints"], d),
        "expert.pos_emb": (1 + e["n_visual"] + e["n_waypoints"], d),
    }
    for i in range(e["layers"]):
        p = f"expert.layers.{i}."
        s[p + "attn_norm.weight"] = (d,)
        s[p + "q_proj.weight"] = (qw, d)
        s[p + "k_proj.weight"] = (kvw, d)
        s[p + "v_proj.weight"] = (kvw, d)
        s[p + "o_proj.weight"] = (d, qw)
        s[p + "ffn_norm.weight"] = (d,)
        s[p + "mlp.gate_proj.weight"] = (e["d_ff"], d)
        s[p + "mlp.up_proj.weight"] = (e["d_ff"], d)
        s[p + "mlp.down_proj.weight"] = (d, e["d_ff"])
    s["expert.norm.weight"] = (d,)
    s["expert.head.0.weight"] = (d, d)
    s["expert.head.0.bias"] = (d,)
    s["expert.head.2.weight"] = (2, d)
    s["expert.head.2.bias"] = (2,)
    return s


def random_expert(specs: Dict[str, Tuple[int, ...]], layers: int, seed: int) -> Callable[[str], np.ndarray]:
    """An untrained expert: norms 1, biases 0, weights uniform with std
    1/sqrt(fan_in) (residual outputs scaled by 1/sqrt(2 layers)), queries and
    position embeddings std 1. Deterministic in the seed and the name."""

    def values(name: str) -> np.ndarray:
        shape = specs[name]
        rng = np.random.default_rng([seed, *name.encode()])
        if name.endswith("norm.weight"):
            return np.ones(shape, np.float32)
        if name.endswith(".bias"):
            return np.zeros(shape, np.float32)
        std = 1.0 if name in ("expert.queries", "expert.pos_emb") else 1.0 / np.sqrt(shape[-1])
        if "o_proj" in name or "down_proj" in name:
            std /= np.sqrt(2.0 * layers)
        a = np.sqrt(3.0) * std
        return rng.uniform(-a, a, size=shape).astype(np.float32)

    return values


# ----------------------------------------------------------------------------------------
# The conversion
# ----------------------------------------------------------------------------------------


HF_DROPPED = re.compile(r"^(lm_head\.weight|.*rotary_emb\.inv_freq)$")


def canonical_backbone_name(name: str) -> str:
    """HF names in LlamaForCausalLM spelling (``model.`` prefix)."""
    if name.startswith(("embed_tokens.", "layers.", "norm.")):
        return "model." + name
    return name


def parse_size(text: str) -> int:
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMGT]?)(i?B)?\s*", text, re.I)
    if not m:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (e.g. 4GB, 500MB)")
    scale = {"": 1, "K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}[m.group(2).upper()]
    if m.group(3) and m.group(3).lower() == "ib":
        scale = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}[m.group(2).upper()]
    return int(float(m.group(1)) * scale)


def storage(values: np.ndarray, dtype: str, name: str, problems: List[str]) -> np.ndarray:
    if not np.isfinite(values).all():
        problems.append(f"`{name}`: holds NaN or infinity")
    elif dtype == "F16" and values.size and float(np.abs(values).max()) > FP16_MAX:
        problems.append(
            f"`{name}`: values up to {float(np.abs(values).max()):g} overflow fp16 (use --dtype bf16 or f32)"
        )
    return st.from_float32(values, dtype)


def convert(args: argparse.Namespace) -> Dict[str, Any]:
    out_dtype = DTYPES[args.dtype]
    problems: List[str] = []
    report: Dict[str, Any] = {
        "lmdrive_checkpoint": os.path.abspath(args.lmdrive),
        "llm": os.path.abspath(args.llm),
        "dtype": out_dtype,
        "notes": [],
    }

    geo, config_out, notes = read_config(args.llm)
    report["notes"].extend(notes)
    hf, hf_files = hf_sources(args.llm, args.trust_pickle)
    report["llm_files"] = [os.path.basename(f) for f in hf_files]
    log(f"{args.llm}: {len(hf)} tensors in {len(hf_files)} file(s); "
        f"{geo['layers']} layers, hidden {geo['hidden']}, vocab {geo['vocab']}")
    lm = lmdrive_sources(args.lmdrive, args.trust_pickle)
    log(f"{args.lmdrive}: {len(lm)} tensors")

    # The backbone: known names kept, the LM head and rotary buffers dropped, the rest unknown.
    vocab = max(args.vocab_size, geo["vocab"])
    bspecs = backbone_specs(geo, geo["vocab"])
    backbone: Dict[str, Source] = {}
    dropped, unknown = [], []
    for s in hf:
        name = canonical_backbone_name(s.name)
        if name in bspecs:
            if name in backbone:
                problems.append(f"{s.origin}: tensor `{s.name}` appears twice")
            backbone[name] = s
        elif HF_DROPPED.match(name):
            dropped.append(s.name)
        else:
            unknown.append(f"{s.name} ({os.path.basename(s.origin)})")
    for name, shape in bspecs.items():
        s = backbone.get(name)
        if s is None:
            problems.append(f"{args.llm}: tensor `{name}` missing (expected shape {list(shape)})")
        elif s.shape != shape:
            problems.append(f"{s.origin}: tensor `{s.name}` has shape {list(s.shape)}, expected {list(shape)}")

    # LMDrive: the heads go with the backbone, the Q-Former side is kept, the rest unknown.
    hspecs = head_specs(geo["hidden"])
    heads: Dict[str, Source] = {}
    kept: Dict[str, Source] = {}
    for s in lm:
        if s.name in hspecs:
            heads[s.name] = s
        elif s.name.startswith(KEPT_PREFIXES):
            kept[s.name] = s
        else:
            unknown.append(f"{s.name} ({os.path.basename(s.origin)})")
    for name, shape in hspecs.items():
        s = heads.get(name)
        if s is None:
            problems.append(f"{args.lmdrive}: tensor `{name}` missing (expected shape {list(shape)})")
        elif s.shape != shape:
            problems.append(f"{args.lmdrive}: tensor `{name}` has shape {list(s.shape)}, expected {list(shape)}")
    missing_kept = [g for g, p in KEPT_GROUPS.items() if not any(n.startswith(p) for n in kept)]

    # The expert: given, or random.
    expert_cfg = expert_geometry(geo, args.expert_d_model, args.expert_d_ff)
    expert_meta_extra: Dict[str, str] = {}
    expert_file: Optional[st.SafetensorsFile] = None
    if args.expert:
        try:
            expert_file = st.SafetensorsFile(args.expert)
        except (OSError, st.SafetensorsError) as e:
            raise ConversionError([str(e)]) from None
        try:
            given = json.loads(expert_file.metadata[EXPERT_METADATA_KEY])
        except (KeyError, ValueError):
            raise ConversionError([f"{args.expert}: no `{EXPERT_METADATA_KEY}` config in its metadata"]) from None
        absent = [k for k in expert_cfg if not isinstance(given, dict) or k not in given]
        if absent:
            raise ConversionError([f"{args.expert}: `{EXPERT_METADATA_KEY}` lacks {', '.join(absent)}"])
        for key in ("layers", "heads", "kv_heads", "head_dim"):
            want = {"layers": geo["layers"], "heads": geo["heads"], "kv_heads": geo["kv_heads"],
                    "head_dim": geo["head_dim"]}[key]
            if given.get(key) != want:
                problems.append(f"{args.expert}: expert `{key}` is {given.get(key)} but the backbone has {want}")
        expert_cfg = given
        expert_origin = f"given: {os.path.abspath(args.expert)}"
    else:
        expert_origin = f"random init (untrained), seed {args.seed}: pass --expert for a trained expert"
        expert_meta_extra["fastslow.expert_origin"] = expert_origin
    especs = expert_specs(expert_cfg, geo["hidden"])
    if expert_file is not None:
        for name, shape in especs.items():
            info = expert_file.tensors.get(name)
            if info is None:
                problems.append(f"{args.expert}: tensor `{name}` missing (expected shape {list(shape)})")
            elif info.shape != shape:
                problems.append(f"{args.expert}: tensor `{name}` has shape {list(info.shape)}, expected {list(shape)}")
        unknown.extend(f"{n} ({os.path.basename(args.expert)})" for n in expert_file.tensors if n not in especs)

    report.update(
        dropped=sorted(dropped),
        unknown=sorted(unknown),
        missing_kept=missing_kept,
        kept=len(kept),
        expert=expert_origin,
    )
    for d in sorted(dropped):
        log(f"dropped (unused by the engine): {d}")
    for u in sorted(unknown):
        log(f"unknown, not converted: {u}")
    for g in missing_kept:
        log(f"missing from the LMDrive checkpoint (kept tensors, not needed by the engine): {g}")
    if problems:
        raise ConversionError(problems)

    # Write into a temporary directory beside DIR, then move it into place.
    out = os.path.abspath(args.out)
    parent = os.path.dirname(out) or "."
    os.makedirs(parent, exist_ok=True)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)) and not args.force:
        raise ConversionError([f"{out}: exists and is not empty (--force replaces it)"])
    tmp = tempfile.mkdtemp(prefix=".fastslow-convert-", dir=parent)
    try:
        write_all(tmp, args, geo, vocab, config_out, backbone, heads, kept, especs, expert_file,
                  expert_cfg, expert_meta_extra, out_dtype, report, problems)
        if problems:
            raise ConversionError(problems)
        if os.path.exists(out):
            shutil.rmtree(out) if os.path.isdir(out) else os.remove(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def write_all(tmp, args, geo, vocab, config_out, backbone, heads, kept, especs, expert_file,
              expert_cfg, expert_meta_extra, out_dtype, report, problems) -> None:
    # Backbone + heads, sharded by bytes in spec order.
    itemsize = 4 if out_dtype == "F32" else 2
    order = list(backbone_specs(geo, vocab)) + list(head_specs(geo["hidden"]))
    shapes = {**backbone_specs(geo, vocab), **head_specs(geo["hidden"])}
    shards: List[List[str]] = [[]]
    acc = 0
    for name in order:
        nbytes = int(np.prod(shapes[name])) * itemsize
        if acc and acc + nbytes > args.shard_size:
            shards.append([])
            acc = 0
        shards[-1].append(name)
        acc += nbytes
    sources = {**backbone, **heads}

    def values(name: str) -> np.ndarray:
        v = sources[name].load()
        if name == "model.embed_tokens.weight" and vocab > v.shape[0]:
            extra = vocab - v.shape[0]
            v = np.concatenate([v, np.repeat(v.mean(axis=0, keepdims=True), extra, axis=0)])
            note = (f"embedding resized {v.shape[0] - extra} -> {vocab} rows (LMDrive's [PAD]); "
                    f"new rows = the mean row")
            report["notes"].append(note)
            log(note)
        return v

    meta = {"format": "pt"}
    weight_map: Dict[str, str] = {}
    total = 0
    n = len(shards)
    for i, names in enumerate(shards):
        file = "model.safetensors" if n == 1 else f"model-{i + 1:05d}-of-{n:05d}.safetensors"
        w = st.Writer(os.path.join(tmp, file), [(x, out_dtype, shapes[x]) for x in names], meta)
        try:
            for x in names:
                w.write(x, storage(values(x), out_dtype, x, problems))
                weight_map[x] = file
        except BaseException:
            w.abort()
            raise
        w.close()
        total += w.total_bytes
        log(f"wrote {file} ({len(names)} tensors, {w.total_bytes / 1e6:.1f} MB)")
    if n > 1:
        with open(os.path.join(tmp, "model.safetensors.index.json"), "w") as f:
            json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2)

    # The expert.
    emeta = {"format": "pt", EXPERT_METADATA_KEY: json.dumps(expert_cfg, separators=(",", ":")), **expert_meta_extra}
    if expert_file is not None:
        load = lambda name: st.to_float32(expert_file.get(name), expert_file.tensors[name].dtype)  # noqa: E731
    else:
        load = random_expert(especs, expert_cfg["layers"], args.seed)
        log("expert: random init (untrained); pass --expert for a trained one")
    w = st.Writer(os.path.join(tmp, "expert.safetensors"), [(x, out_dtype, s) for x, s in especs.items()], emeta)
    try:
        for x in especs:
            w.write(x, storage(load(x), out_dtype, x, problems))
    except BaseException:
        w.abort()
        raise
    w.close()
    log(f"wrote expert.safetensors ({len(especs)} tensors, {w.total_bytes / 1e6:.1f} MB)")

    # The Q-Former side, for later use.
    if kept:
        names = sorted(kept)
        w = st.Writer(os.path.join(tmp, "lmdrive.safetensors"),
                      [(x, out_dtype, kept[x].shape) for x in names],
                      {"format": "pt", "source": os.path.basename(args.lmdrive)})
        try:
            for x in names:
                w.write(x, storage(kept[x].load(), out_dtype, x, problems))
        except BaseException:
            w.abort()
            raise
        w.close()
        log(f"wrote lmdrive.safetensors ({len(names)} tensors: Q-Former, query tokens, ln_vision, llm_proj)")

    config_out = dict(config_out, vocab_size=vocab,
                      torch_dtype={"F16": "float16", "BF16": "bfloat16", "F32": "float32"}[out_dtype])
    with open(os.path.join(tmp, "config.json"), "w") as f:
        json.dump(config_out, f, indent=2)
    with open(os.path.join(tmp, "conversion.json"), "w") as f:
        json.dump(report, f, indent=2)


def main(argv: Optional[Iterable[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m fastslow.convert",
        description="LMDrive's released checkpoint and its base LLaMA as a fastslow checkpoint.",
    )
    p.add_argument("--lmdrive", required=True, metavar="CKPT.pth", help="LMDrive's checkpoint (torch pickle)")
    p.add_argument("--llm", required=True, metavar="HF_DIR", help="the base Hugging Face LLaMA / Vicuna / LLaVA directory")
    p.add_argument("--out", required=True, metavar="DIR", help="the engine checkpoint to write")
    p.add_argument("--expert", metavar="FILE", help="a trained action expert (safetensors with fastslow.expert metadata)")
    p.add_argument("--dtype", choices=sorted(DTYPES), default="f16", help="stored dtype (default f16)")
    p.add_argument("--vocab-size", type=int, default=LMDRIVE_VOCAB, help="embedding rows (LMDrive: 32001)")
    p.add_argument("--shard-size", type=parse_size, default=parse_size("4GB"), help="largest backbone shard (default 4GB)")
    p.add_argument("--expert-d-model", type=int, default=512, help="random expert width (default 512)")
    p.add_argument("--expert-d-ff", type=int, default=1376, help="random expert FFN width (default 1376)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random expert")
    p.add_argument("--trust-pickle", action="store_true", help="load pickles that hold more than tensors (runs their code)")
    p.add_argument("--force", action="store_true", help="replace DIR if it exists")
    args = p.parse_args(list(argv) if argv is not None else None)
    try:
        report = convert(args)
    except ConversionError as e:
        print(f"error: {len(e.problems)} problem(s) found, nothing written:", file=sys.stderr)
        for problem in e.problems:
            print(f"  - {problem}", file=sys.stderr)
        return 2
    n_unknown = len(report["unknown"])
    log(f"converted into {os.path.abspath(args.out)} ({n_unknown} unknown name(s) reported; "
        f"details in conversion.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
