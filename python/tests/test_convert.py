"""python -m fastslow.convert on a synthetic LMDrive checkpoint (a torch
pickle with LMDrive's real key names) and tiny base LLaMA directories in
each layout (safetensors or .bin, sharded or not, F16 or BF16)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import fastslow
from fastslow import _safetensors as st

torch = pytest.importorskip("torch")

H, FFN, LAYERS, HEADS, KV_HEADS, VOCAB = 64, 172, 2, 4, 2, 32000
QF = 32  # the synthetic Q-Former's width (BERT-base is 768)


def llama_tensors(seed=0):
    g = torch.Generator().manual_seed(seed)
    hd = H // HEADS

    def w(*shape, std=None):
        std = std if std is not None else 1.0 / shape[-1] ** 0.5
        return torch.randn(*shape, generator=g) * std

    t = {"model.embed_tokens.weight": w(VOCAB, H, std=1.0)}
    for i in range(LAYERS):
        p = f"model.layers.{i}."
        t[p + "input_layernorm.weight"] = 1 + 0.1 * w(H, std=1.0)
        t[p + "self_attn.q_proj.weight"] = w(HEADS * hd, H)
        t[p + "self_attn.k_proj.weight"] = w(KV_HEADS * hd, H)
        t[p + "self_attn.v_proj.weight"] = w(KV_HEADS * hd, H)
        t[p + "self_attn.o_proj.weight"] = w(H, HEADS * hd)
        t[p + "post_attention_layernorm.weight"] = 1 + 0.1 * w(H, std=1.0)
        t[p + "mlp.gate_proj.weight"] = w(FFN, H)
        t[p + "mlp.up_proj.weight"] = w(FFN, H)
        t[p + "mlp.down_proj.weight"] = w(H, FFN)
    t["model.norm.weight"] = 1 + 0.1 * w(H, std=1.0)
    t["lm_head.weight"] = w(VOCAB, H)
    return t


def llama_config(**extra):
    cfg = {
        "architectures": ["LlamaForCausalLM"], "model_type": "llama", "hidden_act": "silu",
        "hidden_size": H, "intermediate_size": FFN, "num_hidden_layers": LAYERS,
        "num_attention_heads": HEADS, "num_key_value_heads": KV_HEADS, "rms_norm_eps": 1e-5,
        "max_position_embeddings": 512, "vocab_size": VOCAB, "rope_theta": 10000.0,
        "bos_token_id": 1, "eos_token_id": 2, "tie_word_embeddings": False,
    }
    cfg.update(extra)
    return cfg


def write_safetensors_llm(d, dtype=torch.float16):
    os.makedirs(d)
    tensors = llama_tensors()
    store = {"F16": np.float16, "F32": np.float32}[{torch.float16: "F16", torch.float32: "F32"}[dtype]]
    name = "F16" if dtype == torch.float16 else "F32"
    st.write_file(os.path.join(d, "model.safetensors"),
                  {k: (name, v.to(dtype).numpy().astype(store)) for k, v in tensors.items()},
                  {"format": "pt"})
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(llama_config(torch_dtype="float16"), f)
    return tensors


def write_bin_llm(d):
    """Two bf16 .bin shards with an index, a rotary buffer and a LLaVA projector."""
    os.makedirs(d)
    tensors = {k: v.to(torch.bfloat16) for k, v in llama_tensors().items()}
    tensors["model.layers.0.self_attn.rotary_emb.inv_freq"] = torch.ones(H // HEADS // 2)
    tensors["model.mm_projector.0.weight"] = torch.zeros(H, 16)
    names = sorted(tensors)
    halves = [names[: len(names) // 2], names[len(names) // 2:]]
    weight_map = {}
    for i, part in enumerate(halves):
        file = f"pytorch_model-{i + 1:05d}-of-00002.bin"
        torch.save({k: tensors[k] for k in part}, os.path.join(d, file))
        weight_map.update({k: file for k in part})
    with open(os.path.join(d, "pytorch_model.bin.index.json"), "w") as f:
        json.dump({"metadata": {}, "weight_map": weight_map}, f)
    cfg = llama_config(torch_dtype="bfloat16", model_type="llava", mm_hidden_size=16)
    cfg.pop("rope_theta")
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(cfg, f)
    return tensors


def lmdrive_state(seed=1, drop=()):
    g = torch.Generator().manual_seed(seed)

    def w(*shape):
        return torch.randn(*shape, generator=g) * 0.05

    sd = {
        "waypoints_predictor.0.weight": w(H, H), "waypoints_predictor.0.bias": w(H),
        "waypoints_predictor.2.weight": w(10, H), "waypoints_predictor.2.bias": w(10),
        "end_predictor.0.weight": w(H, H), "end_predictor.0.bias": w(H),
        "end_predictor.2.weight": w(2, H), "end_predictor.2.bias": w(2),
        "llm_proj.weight": w(H, QF), "llm_proj.bias": w(H),
        "query_tokens": w(1, 4, QF),
        "ln_vision.weight": 1 + w(256), "ln_vision.bias": w(256),
        "Qformer.bert.embeddings.word_embeddings.weight": w(100, QF),
        "Qformer.bert.embeddings.LayerNorm.weight": 1 + w(QF),
        "Qformer.bert.encoder.layer.0.attention.self.query.weight": w(QF, QF),
        "Qformer.bert.encoder.layer.0.crossattention.self.key.weight": w(QF, 256),
        # The GRU-decoder variant's head: not an LMDrive head the engine runs.
        "waypoints_fc.0.weight": w(H, H),
    }
    for k in drop:
        del sd[k]
    return sd


def write_pth(path, **kw):
    sd = lmdrive_state(**kw)
    torch.save({"model": sd, "optimizer": {"state": {}, "param_groups": []},
                "config": {"run": {"init_lr": 1e-4}}, "scaler": None, "epoch": 5}, path)
    return sd


def convert(*args):
    return subprocess.run([sys.executable, "-m", "fastslow.convert", *map(str, args)],
                          capture_output=True, text=True)


def f16(t):
    return t.float().numpy().astype(np.float16)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("convert")
    llm = tmp / "llava-7b"
    base = write_safetensors_llm(str(llm))
    pth = tmp / "lmdrive_llava.pth"
    sd = write_pth(pth)
    out = tmp / "engine"
    r = convert("--lmdrive", pth, "--llm", llm, "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    return {"out": out, "llm": llm, "pth": pth, "base": base, "sd": sd, "stdout": r.stdout}


def test_reports_dropped_and_unknown_names(converted):
    out = converted["stdout"]
    assert "dropped (unused by the engine): lm_head.weight" in out
    assert "unknown, not converted: waypoints_fc.0.weight (lmdrive_llava.pth)" in out
    report = json.load(open(converted["out"] / "conversion.json"))
    assert report["unknown"] == ["waypoints_fc.0.weight (lmdrive_llava.pth)"]
    assert report["dropped"] == ["lm_head.weight"] and report["missing_kept"] == []
    assert report["expert"].startswith("random init (untrained)")


def test_output_is_an_engine_checkpoint(converted):
    out = converted["out"]
    cfg = json.load(open(out / "config.json"))
    assert cfg["vocab_size"] == 32001 and cfg["rope_theta"] == 10000.0
    assert cfg["torch_dtype"] == "float16" and cfg["model_type"] == "llama"
    info = fastslow.inspect(out)
    assert info["vocab_size"] == 32001 and info["num_layers"] == LAYERS
    model = fastslow.Model.load(out)
    assert model.frame_shape == (4, H) and model.config["expert"]["d_model"] == 512
    assert sorted(os.listdir(out)) == ["config.json", "conversion.json", "expert.safetensors",
                                       "lmdrive.safetensors", "model.safetensors"]


def test_cli_inspect_accepts_it(converted):
    exe = os.environ.get("FASTSLOW_BIN")
    if not exe:
        pytest.skip("FASTSLOW_BIN is not set (the Rust driver sets it)")
    r = subprocess.run([exe, "inspect", str(converted["out"])], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "valid" in r.stdout and "vocab 32001" in r.stdout


def test_tensors_are_the_sources_in_fp16(converted):
    out, base, sd = converted["out"], converted["base"], converted["sd"]
    model = st.SafetensorsFile(str(out / "model.safetensors"))
    assert all(t.dtype == "F16" for t in model.tensors.values())
    assert "lm_head.weight" not in model.tensors
    emb = model.get("model.embed_tokens.weight")
    src = f16(base["model.embed_tokens.weight"])
    assert emb.shape == (32001, H)
    np.testing.assert_array_equal(emb[:VOCAB], src)
    # LMDrive's [PAD] row: the mean of the others (LMDrive never saves nor attends to it).
    np.testing.assert_allclose(emb[VOCAB], src.astype(np.float32).mean(0), rtol=1e-3, atol=1e-3)
    for name in ("model.layers.1.mlp.down_proj.weight", "model.norm.weight"):
        np.testing.assert_array_equal(model.get(name), f16(base[name]))
    for name in ("waypoints_predictor.0.weight", "end_predictor.2.bias"):
        np.testing.assert_array_equal(model.get(name), f16(sd[name]))
    kept = st.SafetensorsFile(str(out / "lmdrive.safetensors"))
    assert sorted(kept.tensors) == sorted(k for k in sd if not k.startswith(
        ("waypoints_predictor", "end_predictor", "waypoints_fc")))
    np.testing.assert_array_equal(kept.get("query_tokens"), f16(sd["query_tokens"]))
    expert = st.SafetensorsFile(str(out / "expert.safetensors"))
    meta = json.loads(expert.metadata["fastslow.expert"])
    assert (meta["layers"], meta["heads"], meta["kv_heads"], meta["head_dim"]) == (LAYERS, HEADS, KV_HEADS, H // HEADS)
    assert "untrained" in expert.metadata["fastslow.expert_origin"]


def test_converted_heads_match_transformers(converted):
    """The engine's legacy recompute over [instruction | frame] on the
    converted checkpoint against transformers' LlamaModel on the base
    directory with LMDrive's waypoints_predictor on top (fp32)."""
    transformers = pytest.importorskip("transformers")
    llama = transformers.LlamaModel.from_pretrained(str(converted["llm"]), dtype=torch.float32,
                                                    attn_implementation="eager")
    sd = converted["sd"]
    ids = [1, 450, 1023, 31999, 7]
    rng = np.random.default_rng(3)
    frame = rng.standard_normal((4, H)).astype(np.float32)
    with torch.no_grad():
        emb = llama.get_input_embeddings()(torch.tensor([ids]))
        x = torch.cat([emb, torch.from_numpy(frame)[None]], 1)
        h = llama(inputs_embeds=x, position_ids=torch.arange(x.shape[1])[None]).last_hidden_state[0, -1]
        hid = torch.relu(h @ sd["waypoints_predictor.0.weight"].T + sd["waypoints_predictor.0.bias"])
        want = (hid @ sd["waypoints_predictor.2.weight"].T + sd["waypoints_predictor.2.bias"]).numpy()
    agent = fastslow.Agent(fastslow.Model.load(converted["out"]), mode="legacy", execution="sync")
    agent.set_instruction(ids)
    got = agent.tick(frame).backbone_waypoints.reshape(-1)
    err = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert err < 1e-2, (err, got, want)


def test_sharded_bf16_bin_base(tmp_path):
    llm = tmp_path / "llava-bin"
    write_bin_llm(str(llm))
    pth = tmp_path / "ckpt.pth"
    write_pth(pth)
    out = tmp_path / "engine"
    r = convert("--lmdrive", pth, "--llm", llm, "--out", out, "--shard-size", "1MB")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "unknown, not converted: model.mm_projector.0.weight" in r.stdout
    assert "dropped (unused by the engine): model.layers.0.self_attn.rotary_emb.inv_freq" in r.stdout
    assert os.path.exists(out / "model.safetensors.index.json")
    shards = [f for f in os.listdir(out) if f.startswith("model-")]
    assert len(shards) >= 2
    info = fastslow.inspect(out)
    assert info["backbone_files"] == len(shards) and info["vocab_size"] == 32001
    cfg = json.load(open(out / "config.json"))
    assert cfg["model_type"] == "llama" and "mm_hidden_size" not in cfg


def test_missing_names_fail_and_write_nothing(tmp_path):
    llm = tmp_path / "llm"
    write_safetensors_llm(str(llm))
    # Drop one backbone tensor from the base directory.
    f = st.SafetensorsFile(str(llm / "model.safetensors"))
    keep = {n: (t.dtype, np.array(f.get(n))) for n, t in f.tensors.items()
            if n != "model.layers.1.mlp.up_proj.weight"}
    del f
    st.write_file(str(llm / "model.safetensors"), keep, {"format": "pt"})
    pth = tmp_path / "ckpt.pth"
    write_pth(pth, drop=("end_predictor.2.bias", "query_tokens"))
    out = tmp_path / "engine"
    r = convert("--lmdrive", pth, "--llm", llm, "--out", out)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "2 problem(s) found, nothing written" in r.stderr
    assert "tensor `model.layers.1.mlp.up_proj.weight` missing (expected shape [172, 64])" in r.stderr
    assert "tensor `end_predictor.2.bias` missing (expected shape [2])" in r.stderr
    # A kept (Q-Former side) tensor that is missing is reported, not fatal.
    assert "missing from the LMDrive checkpoint (kept tensors, not needed by the engine): query_tokens" in r.stdout
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".fastslow-convert-")]


def test_wrong_shapes_and_existing_output(tmp_path, converted):
    llm = converted["llm"]
    pth = tmp_path / "wide.pth"
    sd = lmdrive_state()
    sd["waypoints_predictor.2.weight"] = torch.zeros(10, H + 1)
    torch.save({"model": sd}, pth)
    r = convert("--lmdrive", pth, "--llm", llm, "--out", tmp_path / "x")
    assert r.returncode == 2
    assert "`waypoints_predictor.2.weight` has shape [10, 65], expected [10, 64]" in r.stderr
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = convert("--lmdrive", converted["pth"], "--llm", llm, "--out", out)
    assert r.returncode == 2 and "exists and is not empty (--force replaces it)" in r.stderr
    assert (out / "keep.txt").exists()
    r = convert("--lmdrive", converted["pth"], "--llm", llm, "--out", out, "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "keep.txt").exists() and fastslow.inspect(out)["num_layers"] == LAYERS


def test_a_given_expert_is_checked_and_used(tmp_path, converted):
    expert = converted["out"] / "expert.safetensors"
    out = tmp_path / "with-expert"
    r = convert("--lmdrive", converted["pth"], "--llm", converted["llm"], "--out", out,
                "--expert", expert, "--dtype", "bf16")
    assert r.returncode == 0, r.stderr
    meta = st.SafetensorsFile(str(out / "expert.safetensors")).metadata
    assert "fastslow.expert_origin" not in meta
    assert json.load(open(out / "conversion.json"))["expert"].startswith("given: ")
    assert fastslow.inspect(out)["expert"]["tensors"] > 0
    # An expert of another geometry is refused.
    bad = tmp_path / "bad-expert.safetensors"
    f = st.SafetensorsFile(str(expert))
    cfg = json.loads(f.metadata["fastslow.expert"])
    cfg["layers"] = LAYERS + 1
    st.write_file(str(bad), {n: (t.dtype, np.array(f.get(n))) for n, t in f.tensors.items()},
                  {"fastslow.expert": json.dumps(cfg)})
    r = convert("--lmdrive", converted["pth"], "--llm", converted["llm"], "--out", tmp_path / "y",
                "--expert", bad)
    assert r.returncode == 2 and "expert `layers` is 3 but the backbone has 2" in r.stderr
