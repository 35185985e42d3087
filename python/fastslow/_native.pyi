"""Type stubs of fastslow._native (the Rust engine; python/src/lib.rs)."""

from os import PathLike
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, "PathLike[str]"]
_Floats = Union[Sequence[float], npt.NDArray[np.floating[Any]]]
_TokenIds = Union[Sequence[int], npt.NDArray[np.integer[Any]]]
_Frame = Union[npt.NDArray[np.float32], npt.NDArray[np.float16]]

class FastslowError(Exception):
    """Base class of the engine's errors; the message is the engine's."""

class InputError(FastslowError):
    """Bad arguments or tick input (a token past the vocabulary, a frame of the
    wrong shape, NaN in the ego state, a tick before an instruction)."""

class LoadError(FastslowError):
    """An unusable checkpoint: the message names the file, the tensor and the problem."""

class BackendError(FastslowError):
    """A device failure: no driver or adapter, out of memory, a failed launch."""

class OutOfMemoryError(FastslowError):
    """An allocation the device cannot hold (a KV cache too large for it), refused
    before it was made; the message gives the bytes needed and free."""

class Model:
    """A model loaded on one backend; any number of agents share it."""

    @staticmethod
    def load(path: _Path, backend: str = "cpu") -> "Model":
        """Opens and validates a checkpoint directory and uploads it to
        ``backend``: "cpu", "cuda", "cuda:N" or "wgpu" (GIL released)."""
    @staticmethod
    def synthetic(preset: str = "tiny", seed: int = 0, backend: str = "cpu") -> "Model":
        """A random model of a preset ("tiny" or "llama7b") built in memory."""
    @property
    def backend(self) -> str: ...
    @property
    def device(self) -> str: ...
    @property
    def source(self) -> str: ...
    @property
    def hidden_size(self) -> int: ...
    @property
    def n_visual(self) -> int: ...
    @property
    def n_waypoints(self) -> int: ...
    @property
    def vocab_size(self) -> int: ...
    @property
    def num_layers(self) -> int: ...
    @property
    def frame_shape(self) -> Tuple[int, int]:
        """``(n_visual, hidden_size)``: the shape ``Agent.tick`` takes."""
    @property
    def config(self) -> Dict[str, Dict[str, Any]]:
        """``{"backbone": {...}, "expert": {...}}``."""

class StageTimes:
    """Wall-clock milliseconds per stage of one tick; None where a stage did not run."""

    expert_ms: Optional[float]
    append_ms: Optional[float]
    rebuild_ms: Optional[float]
    recompute_ms: Optional[float]
    heads_ms: Optional[float]
    total_ms: float
    def as_dict(self) -> Dict[str, float]: ...

class Completion:
    """A slow-system job that finished (reported by the tick that learned of it)."""

    work: str
    scheduled_tick: int
    outcome: str
    version: Optional[int]
    error: Optional[str]
    work_ms: float
    heads_ms: Optional[float]
    queued_ms: float
    turnaround_ms: float

class TickOutput:
    """What one tick produced: the command and how fresh it is."""

    tick: int
    waypoints: npt.NDArray[np.float32]
    """float32 (n_waypoints, 2): (x, y) in metres, ego frame."""
    fresh: bool
    slow: str
    """The slow work this tick scheduled: "-", "append", "rebuild(notice)", "recompute", ..."""
    visible_frames: int
    staleness_ticks: int
    staleness_ms: float
    command_tick: Optional[int]
    command_age_ms: float
    end_prob: Optional[float]
    backbone_waypoints: Optional[npt.NDArray[np.float32]]
    snapshot_version: int
    latency_ms: float
    deadline_missed: bool
    slow_busy: bool
    completed: List[Completion]
    degraded: Optional[str]
    times: StageTimes

class Agent:
    """One agent: its own KV cache and schedule on a model."""

    def __init__(
        self,
        model: Model,
        k: int = 4,
        mode: str = "fastslow",
        execution: str = "async",
        *,
        window_cap: int = 40,
        keep_on_cap: int = 20,
        end_threshold: float = 0.75,
        max_instruction_tokens: int = 64,
        max_notice_tokens: int = 32,
        visible_lag_frames: int = 0,
        replay_period: int = 2,
        deadline_ms: float = 50.0,
    ) -> None:
        """mode: "fastslow", "legacy" or "frameskip"; execution: "sync" or "async"."""
    @property
    def model(self) -> Model: ...
    @property
    def config(self) -> Dict[str, Any]: ...
    @property
    def mode(self) -> str: ...
    @property
    def execution(self) -> str: ...
    @property
    def k(self) -> int: ...
    @property
    def slow_busy(self) -> bool: ...
    @property
    def degraded(self) -> Optional[str]: ...
    def set_instruction(self, token_ids: _TokenIds) -> None:
        """A new instruction (token ids, BOS first): history dropped, cache rebuilt at the next tick."""
    def notice(self, token_ids: _TokenIds) -> None:
        """A runtime notice, inserted after the frames seen so far."""
    def reset(self) -> None:
        """A new episode: instruction, history, cache and tick count cleared."""
    def wait_slow_idle(self) -> None:
        """Blocks (GIL released) until the slow system is idle."""
    def prepare(self) -> None:
        """Between ticks: the next expert tick recorded ahead where the backend does that (wgpu with FASTSLOW_WGPU_RECORD_AHEAD=1); optional."""
    def tick(
        self,
        frame_tokens: _Frame,
        speed: float = 0.0,
        target: Optional[_Floats] = None,
        control: Optional[_Floats] = None,
        prev_waypoints: Optional[_Floats] = None,
    ) -> TickOutput:
        """One 50 ms tick (GIL released). frame_tokens: (n_visual, hidden) or
        flat, float32 (read in place when C-contiguous) or float16."""

def inspect(path: _Path) -> Dict[str, Any]:
    """Validates a checkpoint directory as ``fastslow inspect`` does; raises LoadError."""
