"""fastslow.Model and fastslow.Agent: numpy in and out, the engine's schedule,
its errors as exceptions, the GIL released during ticks."""

import sys
import threading
import time

import numpy as np
import pytest

import fastslow
from conftest import frame

INSTRUCTION = [1, 17, 42, 99, 7]


def sync_agent(model, **kw):
    agent = fastslow.Agent(model, execution="sync", **kw)
    agent.set_instruction(INSTRUCTION)
    return agent


def test_model_describes_itself(tiny_model):
    m = tiny_model
    assert (m.backend, m.hidden_size, m.n_visual, m.n_waypoints) == ("cpu", 128, 4, 5)
    assert m.frame_shape == (4, 128) and m.vocab_size == 512 and m.num_layers == 4
    assert m.config["backbone"]["num_key_value_heads"] == 2
    assert m.config["expert"]["d_model"] == 64
    assert "tiny preset" in repr(m)


def test_load_and_inspect_a_checkpoint_directory(tiny_ckpt):
    m = fastslow.Model.load(tiny_ckpt, backend="cpu")
    assert m.frame_shape == (4, 128) and m.source == tiny_ckpt
    info = fastslow.inspect(tiny_ckpt)
    assert info["num_layers"] == 4 and info["backbone_files"] >= 2
    assert info["expert"]["tensors"] > 0


def test_load_errors_carry_the_engine_message(tmp_path, tiny_ckpt):
    with pytest.raises(fastslow.LoadError, match="not a checkpoint directory"):
        fastslow.Model.load(tmp_path / "absent")
    with pytest.raises(fastslow.InputError, match="unknown backend `tpu`"):
        fastslow.Model.load(tiny_ckpt, backend="tpu")
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("config.json", "model.safetensors.index.json"):
        (broken / name).write_bytes(open(f"{tiny_ckpt}/{name}", "rb").read())
    with pytest.raises(fastslow.LoadError) as e:
        fastslow.Model.load(broken)
    # Every problem at once: the shards and the expert are missing.
    assert "expert.safetensors" in str(e.value) and "problems found" in str(e.value)
    assert issubclass(fastslow.LoadError, fastslow.FastslowError)


def test_fastslow_schedule_in_sync_execution(tiny_model):
    agent = sync_agent(tiny_model, k=4)
    assert agent.config["execution"] == "sync" and agent.k == 4
    slow, stale, visible = [], [], []
    for t in range(12):
        out = agent.tick(frame(t), speed=0.5 * t, target=(5.0, 0.25 * t), control=(0.0, 0.3, 0.0))
        assert out.tick == t and out.fresh and out.command_tick == t
        assert out.waypoints.dtype == np.float32 and out.waypoints.shape == (5, 2)
        assert np.isfinite(out.waypoints).all()
        assert out.times.expert_ms is not None and out.times.total_ms >= out.times.expert_ms
        assert out.latency_ms > 0 and out.degraded is None and not out.slow_busy
        if out.slow == "-":
            assert out.end_prob is None and out.backbone_waypoints is None
        else:
            assert 0.0 <= out.end_prob <= 1.0 and out.backbone_waypoints.shape == (5, 2)
            assert [c.outcome for c in out.completed] == ["published"]
        slow.append(out.slow)
        stale.append(out.staleness_ticks)
        visible.append(out.visible_frames)
        if t == 5:
            agent.notice([1, 300, 301])
    assert slow == ["rebuild(instruction)", "-", "-", "-", "append", "-",
                    "rebuild(notice)", "-", "-", "-", "append", "-"]
    assert stale == [0, 1, 2, 3, 0, 1, 0, 1, 2, 3, 0, 1]
    assert visible == [1, 1, 1, 1, 2, 2, 3, 3, 3, 3, 4, 4]
    assert set(out.times.as_dict()) == {"expert_ms", "total_ms"}


def test_the_same_ticks_give_the_same_waypoints(tiny_model):
    a, b = sync_agent(tiny_model), sync_agent(tiny_model)
    for t in range(6):
        wa = a.tick(frame(t), speed=1.0).waypoints
        wb = b.tick(frame(t).reshape(-1), speed=1.0).waypoints  # flat frames too
        np.testing.assert_array_equal(wa, wb)


def test_float16_strided_and_readonly_frames(tiny_model):
    # k / 32 is exact in fp16, so every layout carries the same values.
    values = ((np.arange(512) % 33 - 16) / 32.0).reshape(4, 128)
    f32 = values.astype(np.float32)
    strided = np.asfortranarray(f32)  # not C-contiguous: converted once
    readonly = f32.copy()
    readonly.flags.writeable = False  # read in place
    outs = []
    for arr in (f32, values.astype(np.float16), strided, readonly):
        outs.append(sync_agent(tiny_model).tick(arr).waypoints)
    for w in outs[1:]:
        np.testing.assert_array_equal(outs[0], w)
    with pytest.raises(TypeError, match="dtype float64 is not supported"):
        sync_agent(tiny_model).tick(values)
    with pytest.raises(TypeError, match="expected a numpy array"):
        sync_agent(tiny_model).tick(f32.tolist())


def test_bad_input_raises_input_error(tiny_model):
    agent = fastslow.Agent(tiny_model, execution="sync")
    with pytest.raises(fastslow.InputError, match="tick before set_instruction"):
        agent.tick(frame(0))
    with pytest.raises(fastslow.InputError, match="notice before set_instruction"):
        agent.notice([1, 2])
    with pytest.raises(fastslow.InputError, match="outside the vocabulary of 512"):
        agent.set_instruction([1, 600])
    with pytest.raises(fastslow.InputError, match="token id -3 is not a valid id"):
        agent.set_instruction([1, -3])
    with pytest.raises(TypeError, match="got a str"):
        agent.set_instruction("Drive safely.")
    agent.set_instruction(np.array(INSTRUCTION, dtype=np.int64))
    with pytest.raises(fastslow.InputError, match=r"shape \[4, 127\], expected \(4, 128\)"):
        agent.tick(np.zeros((4, 127), np.float32))
    bad = frame(0)
    bad[1, 2] = np.nan
    with pytest.raises(fastslow.InputError, match="frame value 130 is NaN"):
        agent.tick(bad)
    with pytest.raises(fastslow.InputError, match="ego state holds NaN"):
        agent.tick(frame(0), speed=float("inf"))
    with pytest.raises(fastslow.InputError, match="target has 3 values, expected 2"):
        agent.tick(frame(0), target=(1.0, 2.0, 3.0))
    with pytest.raises(fastslow.InputError, match=r"prev_waypoints must have shape \(5, 2\)"):
        agent.tick(frame(0), prev_waypoints=np.zeros((4, 2)))
    # Refused input changed nothing: the first good tick is tick 0.
    assert agent.tick(frame(0)).tick == 0
    for kwargs, message in [
        ({"mode": "turbo"}, "unknown mode `turbo`"),
        ({"execution": "later"}, "unknown execution `later`"),
        ({"k": 0}, "k and the replay period must be at least 1"),
        ({"keep_on_cap": 50}, "must satisfy 1 <= kept <= cap"),
        ({"window_cap": 1000}, "but the backbone has max_position_embeddings 1024"),
    ]:
        with pytest.raises(fastslow.InputError, match=message):
            fastslow.Agent(tiny_model, **kwargs)


def test_teacher_forced_state_changes_the_command(tiny_model):
    own = sync_agent(tiny_model).tick(frame(0)).waypoints
    forced = sync_agent(tiny_model).tick(frame(0), prev_waypoints=np.full((5, 2), 3.0)).waypoints
    assert not np.array_equal(own, forced)


def test_legacy_mode_recomputes_every_second_tick(tiny_model):
    agent = sync_agent(tiny_model, mode="legacy")
    prev = None
    for t in range(6):
        out = agent.tick(frame(t))
        if t % 2 == 0:
            assert out.fresh and out.slow.startswith("recompute")
            np.testing.assert_array_equal(out.waypoints, out.backbone_waypoints)
            assert out.times.recompute_ms is not None and out.times.expert_ms is None
        else:
            assert not out.fresh and out.slow == "-" and out.command_tick == t - 1
            np.testing.assert_array_equal(out.waypoints, prev)
        prev = out.waypoints


def test_reset_starts_a_new_episode(tiny_model):
    agent = sync_agent(tiny_model)
    for t in range(3):
        agent.tick(frame(t))
    agent.reset()
    with pytest.raises(fastslow.InputError, match="tick before set_instruction"):
        agent.tick(frame(0))
    agent.set_instruction(INSTRUCTION)
    fresh = sync_agent(tiny_model)
    np.testing.assert_array_equal(agent.tick(frame(0)).waypoints, fresh.tick(frame(0)).waypoints)


def test_async_execution_never_waits(tiny_model):
    agent = fastslow.Agent(tiny_model)  # execution="async" by default
    assert agent.execution == "async"
    agent.set_instruction(INSTRUCTION)
    published = []
    for t in range(10):
        out = agent.tick(frame(t))
        assert out.tick == t and out.fresh and np.isfinite(out.waypoints).all()
        published += [c.work for c in out.completed if c.outcome == "published"]
        agent.prepare()  # between ticks: nothing to record ahead on the CPU
        agent.wait_slow_idle()
    assert not agent.slow_busy and agent.degraded is None
    assert published == ["rebuild(instruction)", "append", "append"]


def test_the_gil_is_released_during_ticks(tiny_model):
    """While one thread is inside tick, Python keeps running in another: the
    main thread covers most of the tick time with its own iterations (with
    the GIL held it could run at most one switch interval per tick)."""
    agent = sync_agent(tiny_model)
    agent.tick(frame(0))
    in_tick, done = threading.Event(), threading.Event()
    tick_time = [0.0]

    def ticker():
        for t in range(1, 21):
            in_tick.set()
            t0 = time.perf_counter()
            agent.tick(frame(t))
            tick_time[0] += time.perf_counter() - t0
            in_tick.clear()
        done.set()

    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)
    covered, last = 0.0, None
    try:
        th = threading.Thread(target=ticker)
        th.start()
        while not done.is_set():
            now = time.perf_counter()
            if in_tick.is_set():
                if last is not None and now - last < 0.001:
                    covered += now - last
                last = now
            else:
                last = None
        th.join()
    finally:
        sys.setswitchinterval(old)
    assert covered > 0.3 * tick_time[0], (covered, tick_time[0])


def test_one_agent_shared_by_threads(tiny_model):
    agent = sync_agent(tiny_model)
    ticks = []
    lock = threading.Lock()

    def worker():
        for t in range(8):
            out = agent.tick(frame(t))
            with lock:
                ticks.append(out.tick)

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert sorted(ticks) == list(range(24))
