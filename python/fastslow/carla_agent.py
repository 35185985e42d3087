"""A reference closed-loop agent: what LMDrive's leaderboard agent
(``leaderboard/team_code/lmdriver_agent.py``) does around its model, with
fastslow in the model's place.

- The first 20 ticks (1 s at 20 Hz) are a full brake, and the model is not
  run (LMDrive's start brake).
- Every other tick the visual tokens of the current frame come from a
  function you supply (LMDrive's perception encoder, Q-Former and
  ``llm_proj``; anything that returns ``(n_visual, hidden)`` floats), so the
  agent runs without CARLA.
- The engine's waypoints become a control with LMDrive's PID controllers
  and rule (``control_pid`` and the lines after it in ``run_step``):
  flip the waypoints' y; desired speed = 2 |wp0 - wp1|; aim = mean(wp0, wp1);
  angle = degrees(pi/2 - atan2(aim_y, aim_x)) / 90 (0 below 0.01 m/s);
  steer = clip(PID_turn(angle), -1, 1); delta = clip(desired - speed, 0,
  0.35); throttle = clip(PID_speed(delta), 0, 0.75); brake when desired <
  0.1 or speed / desired > 1.1, and then no throttle; steer *= 0.8. The PIDs
  (turn KP 1.25, KI 0.75, KD 0.3; speed KP 5.0, KI 0.5, KD 1.0) keep a
  window of 40 errors, zeros at first; integral = window mean, derivative =
  the last two errors' difference.
- Mode ``"fastslow"``: the expert's command every tick (the PIDs step at
  20 Hz). Mode ``"legacy"``: LMDrive's schedule, a full recompute every
  second tick; on the ticks in between the previous control is replayed and
  the PIDs do not step, as LMDrive does.
- Instruction changes and notices are passed on when they differ from the
  current ones (LMDrive compares the text); the first instruction, until
  the caller gives one, is LMDrive's "Drive safely.".

LangAuto's misleading-instruction injection and the route planner that
produces instructions, notices and target points stay with the caller (they
are the benchmark's, not the agent's).

Example, inside a CARLA leaderboard agent::

    from fastslow.carla_agent import FastSlowAgent
    model = fastslow.Model.load("lmdrive-fastslow/", backend="cuda")
    agent = FastSlowAgent(model, visual_tokens=my_encoder, tokenize=my_tokenizer)
    ...
    control = agent.run_step(sensor_data, speed=speed, target_point=target)
    return control.to_carla()
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

import numpy as np

from ._native import Agent, Model, TickOutput

__all__ = [
    "ControllerConfig",
    "Control",
    "PIDController",
    "FastSlowAgent",
    "waypoints_to_control",
]

TokenIds = Sequence[int]
Text = Union[str, TokenIds]


@dataclass(frozen=True)
class ControllerConfig:
    """LMDrive's controller constants (``leaderboard/team_code/lmdriver_config.py``)."""

    turn_kp: float = 1.25
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_n: int = 40
    speed_kp: float = 5.0
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_n: int = 40
    #: upper limit of the throttle
    max_throttle: float = 0.75
    #: desired speed (m/s) below which the agent brakes
    brake_speed: float = 0.1
    #: speed / desired speed above which the agent brakes
    brake_ratio: float = 1.1
    #: largest speed error given to the longitudinal PID (m/s)
    clip_delta: float = 0.35
    #: LMDrive scales the steering command by this before sending it
    steer_scale: float = 0.8
    #: ticks of full brake at the start of a route
    start_brake_ticks: int = 20


class PIDController:
    """LMDrive's PID: a window of ``n`` errors (zeros at first), integral =
    the window's mean, derivative = the last error minus the one before."""

    def __init__(self, k_p: float = 1.0, k_i: float = 0.0, k_d: float = 0.0, n: int = 20):
        self.k_p, self.k_i, self.k_d = k_p, k_i, k_d
        self._window: deque = deque([0.0] * n, maxlen=n)

    def step(self, error: float) -> float:
        self._window.append(float(error))
        if len(self._window) >= 2:
            integral = float(np.mean(self._window))
            derivative = self._window[-1] - self._window[-2]
        else:
            integral = derivative = 0.0
        return self.k_p * error + self.k_i * integral + self.k_d * derivative


@dataclass(frozen=True)
class Control:
    """One vehicle command, as CARLA's ``VehicleControl`` takes it."""

    steer: float
    throttle: float
    brake: float

    def as_tuple(self) -> Tuple[float, float, float]:
        """(steer, throttle, brake): the expert's `control` input at the next tick."""
        return (self.steer, self.throttle, self.brake)

    def to_carla(self) -> Any:
        """A ``carla.VehicleControl`` (needs the ``carla`` package)."""
        import carla  # noqa: PLC0415 (only where CARLA is installed)

        return carla.VehicleControl(
            steer=float(self.steer), throttle=float(self.throttle), brake=float(self.brake)
        )


FULL_BRAKE = Control(steer=0.0, throttle=0.0, brake=1.0)


def waypoints_to_control(
    waypoints: Any,
    speed: float,
    turn: PIDController,
    longitudinal: PIDController,
    config: ControllerConfig = ControllerConfig(),
) -> Tuple[Control, Dict[str, Any]]:
    """LMDrive's ``control_pid`` followed by ``run_step``'s clamps: the
    control for ``waypoints`` (5 x 2, LMDrive's convention: forward is
    negative y) at ``speed`` m/s. Steps both PIDs once. Returns the control
    and LMDrive's metadata (desired speed, aim, angle, delta, ...)."""
    wp = np.array(waypoints, dtype=np.float64).reshape(-1, 2).copy()
    if wp.shape[0] < 2:
        raise ValueError(f"need at least 2 waypoints, got {wp.shape[0]}")
    wp[:, 1] *= -1  # LMDrive: "flip y (forward is negative in our waypoints)"
    desired_speed = float(np.linalg.norm(wp[0] - wp[1]) * 2.0)
    brake = desired_speed < config.brake_speed or (speed / desired_speed) > config.brake_ratio
    aim = (wp[1] + wp[0]) / 2.0
    angle = math.degrees(math.pi / 2 - math.atan2(aim[1], aim[0])) / 90
    if speed < 0.01:
        angle = 0.0  # standing still: keep the angle error out of the integral
    steer = float(np.clip(turn.step(angle), -1.0, 1.0))
    delta = float(np.clip(desired_speed - speed, 0.0, config.clip_delta))
    throttle = float(np.clip(longitudinal.step(delta), 0.0, config.max_throttle))
    throttle = throttle if not brake else 0.0
    brake_value = float(brake)
    # run_step: "if brake < 0.05: brake = 0.0; if brake > 0.1: throttle = 0.0"
    if brake_value < 0.05:
        brake_value = 0.0
    if brake_value > 0.1:
        throttle = 0.0
    control = Control(steer=steer * config.steer_scale, throttle=throttle, brake=brake_value)
    metadata = {
        "speed": float(speed),
        "steer": steer,
        "throttle": throttle,
        "brake": brake_value,
        "wp_1": tuple(wp[0]),
        "wp_2": tuple(wp[1]),
        "desired_speed": desired_speed,
        "angle": angle,
        "aim": tuple(aim),
        "delta": delta,
    }
    return control, metadata


@dataclass
class StepRecord:
    """What the last ``run_step`` did (for logging and tests)."""

    step: int
    control: Control
    #: the engine's output; None during the start brake
    output: Optional[TickOutput] = None
    #: LMDrive's control metadata; None where the control was replayed or braked
    metadata: Optional[Dict[str, Any]] = None
    #: the previous control was replayed (legacy mode's in-between ticks)
    replayed: bool = False
    extra: Dict[str, Any] = field(default_factory=dict)


class FastSlowAgent:
    """LMDrive's closed-loop agent with fastslow as its model.

    model: a loaded ``fastslow.Model``. visual_tokens: called with the
    observation of a tick, returns that frame's visual tokens ``(n_visual,
    hidden)`` as float32 or float16. tokenize: turns an instruction or notice
    text into token ids (LMDrive's LLaMA tokenizer with the leading BOS);
    without it, pass token ids to ``set_instruction`` and ``notice``. mode:
    ``"fastslow"`` or ``"legacy"`` (``"frameskip"`` also works: replayed ticks
    replay the control). The remaining keyword arguments go to
    ``fastslow.Agent`` (``k``, ``execution``, ``window_cap``, ...).
    """

    FIRST_INSTRUCTION = "Drive safely."

    def __init__(
        self,
        model: Model,
        visual_tokens: Callable[[Any], Any],
        *,
        tokenize: Optional[Callable[[str], TokenIds]] = None,
        mode: str = "fastslow",
        k: int = 4,
        execution: str = "async",
        controller: ControllerConfig = ControllerConfig(),
        **agent_options: Any,
    ):
        self.model = model
        self.visual_tokens = visual_tokens
        self.tokenize = tokenize
        self.controller = controller
        self.engine = Agent(model, k=k, mode=mode, execution=execution, **agent_options)
        self._reset_state()

    def _reset_state(self) -> None:
        c = self.controller
        self.turn_controller = PIDController(c.turn_kp, c.turn_ki, c.turn_kd, c.turn_n)
        self.speed_controller = PIDController(c.speed_kp, c.speed_ki, c.speed_kd, c.speed_n)
        self.step = -1
        self.instruction: Optional[Tuple[int, ...]] = None
        self.current_notice: Optional[Tuple[int, ...]] = None
        self.prev_control: Control = FULL_BRAKE
        self.last: Optional[StepRecord] = None

    @property
    def mode(self) -> str:
        return self.engine.mode

    def _ids(self, text: Text, what: str) -> Tuple[int, ...]:
        if isinstance(text, str):
            if self.tokenize is None:
                raise TypeError(f"{what} is text but the agent has no tokenize function")
            return tuple(int(t) for t in self.tokenize(text))
        return tuple(int(t) for t in text)

    def set_instruction(self, instruction: Text) -> bool:
        """A new navigation instruction (text with ``tokenize``, or token
        ids). As in LMDrive, the same instruction again changes nothing;
        a different one clears the history and the notice. Returns whether it
        was a change."""
        ids = self._ids(instruction, "instruction")
        if ids == self.instruction:
            return False
        self.engine.set_instruction(list(ids))
        self.instruction = ids
        self.current_notice = None
        return True

    def notice(self, notice: Text) -> bool:
        """A runtime notice (text or token ids), inserted after the frames seen
        so far; the same notice again (or an empty one) changes nothing.
        Returns whether it was new."""
        if isinstance(notice, str) and not notice:
            return False  # LMDrive: an empty notice is no notice
        ids = self._ids(notice, "notice")
        if not ids or ids == self.current_notice:
            return False
        if self.instruction is None:
            self.set_instruction(self._first_instruction())
        self.engine.notice(list(ids))
        self.current_notice = ids
        return True

    def _first_instruction(self) -> Tuple[int, ...]:
        if self.tokenize is None:
            raise TypeError(
                "no instruction yet: call set_instruction with token ids "
                "(or give the agent a tokenize function for LMDrive's 'Drive safely.')"
            )
        return self._ids(self.FIRST_INSTRUCTION, "instruction")

    def reset(self) -> None:
        """A new route: the engine's episode, the PIDs and the tick count."""
        self.engine.reset()
        self._reset_state()

    def run_step(
        self,
        observation: Any,
        speed: float,
        target_point: Sequence[float],
    ) -> Control:
        """One 20 Hz simulation tick: the control to apply.

        observation: whatever ``visual_tokens`` takes (CARLA's sensor dict).
        speed: the speedometer (m/s). target_point: the route's next target
        in the ego frame (LMDrive's ``target_point``).
        """
        self.step += 1
        if self.step < self.controller.start_brake_ticks:
            self.prev_control = FULL_BRAKE
            self.last = StepRecord(step=self.step, control=FULL_BRAKE)
            return FULL_BRAKE
        if self.instruction is None:
            self.set_instruction(self._first_instruction())
        frame = self.visual_tokens(observation)
        out = self.engine.tick(
            frame,
            speed=float(speed),
            target=tuple(float(v) for v in target_point),
            control=self.prev_control.as_tuple(),
        )
        if out.fresh or self.last is None or self.last.output is None:
            control, metadata = waypoints_to_control(
                out.waypoints, float(speed), self.turn_controller, self.speed_controller,
                self.controller,
            )
            record = StepRecord(self.step, control, out, metadata)
        else:
            # Legacy's in-between ticks: LMDrive returns the previous control.
            control = self.prev_control
            record = StepRecord(self.step, control, out, None, replayed=True)
        self.prev_control = control
        self.last = record
        return control
