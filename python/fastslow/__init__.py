"""fastslow: asynchronous fast-slow VLA inference for closed-loop driving.

The engine (a frozen LLaMA backbone caching its KV state every K ticks, an
action expert regressing 5 waypoints at every 50 ms tick) from Python:

    import numpy as np
    import fastslow

    model = fastslow.Model.load("ckpt/", backend="cuda")      # or "wgpu", "cpu"
    agent = fastslow.Agent(model, k=4, mode="fastslow", execution="async")
    agent.set_instruction([1, 15043, 29892])                   # token ids, BOS first
    out = agent.tick(frame_tokens, speed=4.2, target=(12.0, 0.5), control=(0.0, 0.3, 0.0))
    out.waypoints            # float32 (5, 2), metres, ego frame
    out.staleness_ticks, out.times.expert_ms

Modules beside the native core:

- ``fastslow.carla_agent``: LMDrive's leaderboard agent around the model
  (start brake, PID controllers, waypoint-to-control rule), visual tokens
  from a function you supply; runs without CARLA.
- ``fastslow.convert``: ``python -m fastslow.convert --lmdrive CKPT.pth
  --llm HF_DIR --out DIR`` turns LMDrive's released checkpoint and its base
  LLaMA into an engine checkpoint.

Errors of the engine are raised as ``InputError``, ``LoadError``,
``BackendError`` or ``OutOfMemoryError``, all subclasses of
``FastslowError``, with the engine's message.
"""

from ._native import (
    Agent,
    BackendError,
    Completion,
    FastslowError,
    InputError,
    LoadError,
    Model,
    OutOfMemoryError,
    StageTimes,
    TickOutput,
    __version__,
    inspect,
)

__all__ = [
    "Agent",
    "BackendError",
    "Completion",
    "FastslowError",
    "InputError",
    "LoadError",
    "Model",
    "OutOfMemoryError",
    "StageTimes",
    "TickOutput",
    "__version__",
    "inspect",
]
