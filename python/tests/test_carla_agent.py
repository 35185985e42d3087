"""The reference agent against LMDrive's rule, written here again from
shared/LMDRIVE.md: start brake, PIDs, waypoints to control, legacy replay."""

import math

import numpy as np
import pytest

import fastslow
from fastslow.carla_agent import (
    Control,
    ControllerConfig,
    FastSlowAgent,
    PIDController,
    waypoints_to_control,
)
from conftest import frame


class RefPID:
    """Window 40 of errors starting at zeros; integral = window mean;
    derivative = last - previous."""

    def __init__(self, kp, ki, kd, n=40):
        self.kp, self.ki, self.kd = kp, ki, kd
        self.w = [0.0] * n

    def step(self, e):
        self.w = self.w[1:] + [e]
        return self.kp * e + self.ki * sum(self.w) / len(self.w) + self.kd * (self.w[-1] - self.w[-2])


def ref_control(wp, speed, turn, lon):
    """LMDRIVE.md: flip y; desired = 2|wp0 - wp1|; aim = mean(wp0, wp1);
    angle = degrees(pi/2 - atan2(aim_y, aim_x)) / 90 (0 when speed < 0.01);
    steer = clip(PID(angle), -1, 1); delta = clip(desired - speed, 0, 0.35);
    throttle = clip(PID(delta), 0, 0.75); brake when desired < 0.1 or
    speed / desired > 1.1; throttle 0 if brake; steer *= 0.8."""
    (x0, y0), (x1, y1) = [(float(p[0]), -float(p[1])) for p in wp[:2]]
    desired = 2.0 * math.hypot(x0 - x1, y0 - y1)
    brake = desired < 0.1 or speed / desired > 1.1
    ax, ay = (x0 + x1) / 2, (y0 + y1) / 2
    angle = math.degrees(math.pi / 2 - math.atan2(ay, ax)) / 90
    if speed < 0.01:
        angle = 0.0
    steer = min(max(turn.step(angle), -1.0), 1.0)
    delta = min(max(desired - speed, 0.0), 0.35)
    throttle = min(max(lon.step(delta), 0.0), 0.75)
    if brake:
        throttle = 0.0
    return (steer * 0.8, throttle, 1.0 if brake else 0.0)


def ref_pids():
    return RefPID(1.25, 0.75, 0.3), RefPID(5.0, 0.5, 1.0)


def close(a, b):
    return all(math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12) for x, y in zip(a, b))


def test_controller_constants_are_lmdrives():
    c = ControllerConfig()
    assert (c.turn_kp, c.turn_ki, c.turn_kd, c.turn_n) == (1.25, 0.75, 0.3, 40)
    assert (c.speed_kp, c.speed_ki, c.speed_kd, c.speed_n) == (5.0, 0.5, 1.0, 40)
    assert (c.max_throttle, c.brake_speed, c.brake_ratio, c.clip_delta) == (0.75, 0.1, 1.1, 0.35)
    assert (c.steer_scale, c.start_brake_ticks) == (0.8, 20)


def test_pid_window_mean_and_difference():
    pid = PIDController(5.0, 0.5, 1.0, n=40)
    # 39 zeros and 0.35 in the window: 5 * .35 + .5 * .35 / 40 + 1 * .35
    assert math.isclose(pid.step(0.35), 1.75 + 0.004375 + 0.35)
    assert math.isclose(pid.step(0.35), 1.75 + 0.5 * 0.7 / 40 + 0.0)


@pytest.mark.parametrize(
    "wp, speed, want",
    [
        # Straight ahead (forward is negative y), standing: full throttle, no steer.
        ([[0, -1], [0, -2]] + [[0, -3]] * 3, 0.0, (0.0, 0.75, 0.0)),
        # Waypoints on the car: desired speed 0 -> brake.
        ([[0, 0]] * 5, 2.0, (None, 0.0, 1.0)),
        # Desired 2 m/s at 3 m/s: over the 1.1 ratio -> brake.
        ([[0, -1], [0, -2]] + [[0, -3]] * 3, 3.0, (None, 0.0, 1.0)),
    ],
)
def test_waypoints_to_control_cases(wp, speed, want):
    c, meta = waypoints_to_control(np.array(wp, np.float32), speed, *(
        PIDController(1.25, 0.75, 0.3, 40), PIDController(5.0, 0.5, 1.0, 40)))
    if want[0] is not None:
        assert math.isclose(c.steer, want[0], abs_tol=1e-12)
    assert math.isclose(c.throttle, want[1]) and c.brake == want[2]
    assert close(c.as_tuple(), ref_control(np.array(wp), speed, *ref_pids()))


def test_steering_follows_the_aim():
    # Aim to the right (x > 0 after the flip) at speed: positive steer, scaled by 0.8.
    c, meta = waypoints_to_control(np.array([[0.5, -1], [1.0, -2]] + [[1, -3]] * 3), 2.0,
                                   PIDController(1.25, 0.75, 0.3, 40), PIDController(5.0, 0.5, 1.0, 40))
    assert c.steer > 0 and meta["angle"] > 0
    assert math.isclose(c.steer, 0.8 * meta["steer"])


def synthetic_frames(n):
    return [frame(t) for t in range(n)]


def speeds(n):
    # Standing at first (the angle rule), then moving, then fast (the brake ratio).
    return [0.0 if s < 25 else (1.5 if s < 40 else 6.0) for s in range(n)]


@pytest.mark.parametrize("mode", ["fastslow", "legacy"])
def test_agent_controls_follow_the_rule(tiny_model, mode):
    n = 60
    frames = synthetic_frames(n)
    agent = FastSlowAgent(tiny_model, visual_tokens=lambda i: frames[i], mode=mode,
                          execution="sync")
    agent.set_instruction([1, 17, 42, 99, 7])
    turn, lon = ref_pids()
    prev = None
    v = speeds(n)
    for step in range(n):
        control = agent.run_step(step, speed=v[step], target_point=(10.0, 0.5))
        rec = agent.last
        assert rec.step == step
        if step < 20:
            # LMDrive's start brake; the model does not run.
            assert control == Control(0.0, 0.0, 1.0) and rec.output is None
            continue
        out = rec.output
        assert out.tick == step - 20
        if mode == "legacy" and out.tick % 2 == 1:
            # Replayed: the previous control, and the PIDs did not step.
            assert not out.fresh and rec.replayed and control == prev
        else:
            assert out.fresh and not rec.replayed
            want = ref_control(out.waypoints, v[step], turn, lon)
            assert close(control.as_tuple(), want), (step, control, want)
        prev = control


def test_agent_passes_instructions_and_notices_on(tiny_model):
    frames = synthetic_frames(40)
    calls = []

    def tokenize(text):
        calls.append(text)
        return [1] + [2 + ord(ch) % 400 for ch in text]

    agent = FastSlowAgent(tiny_model, visual_tokens=lambda i: frames[i], tokenize=tokenize,
                          execution="sync")
    slow = []
    for step in range(34):
        if step == 25:
            assert agent.set_instruction("Turn left at the next intersection.")
            assert not agent.set_instruction("Turn left at the next intersection.")
        if step == 29:
            assert agent.notice("Pedestrian ahead.")
            assert not agent.notice("Pedestrian ahead.") and not agent.notice("")
        agent.run_step(step, speed=1.0, target_point=(10.0, 0.0))
        if agent.last.output is not None:
            slow.append(agent.last.output.slow)
    # The first instruction is LMDrive's, until the caller gives one.
    assert calls[0] == FastSlowAgent.FIRST_INSTRUCTION
    assert slow[0] == "rebuild(instruction)"
    assert slow[4] == "append"
    assert slow[5] == "rebuild(instruction)"  # step 25: the new instruction
    assert slow[9] == "rebuild(notice)"  # step 29: the notice
    agent.reset()
    assert agent.step == -1 and agent.last is None


def test_agent_needs_an_instruction_or_a_tokenizer(tiny_model):
    agent = FastSlowAgent(tiny_model, visual_tokens=lambda i: frame(i), execution="sync")
    for step in range(20):
        agent.run_step(step, speed=0.0, target_point=(1.0, 0.0))
    with pytest.raises(TypeError, match="no instruction yet"):
        agent.run_step(20, speed=0.0, target_point=(1.0, 0.0))
    with pytest.raises(TypeError, match="no tokenize function"):
        agent.set_instruction("Drive safely.")


def test_engine_errors_reach_the_caller(tiny_model):
    agent = FastSlowAgent(tiny_model, visual_tokens=lambda i: np.zeros((4, 64), np.float32),
                          execution="sync")
    agent.set_instruction([1, 2, 3])
    for step in range(20):
        agent.run_step(step, speed=0.0, target_point=(1.0, 0.0))
    with pytest.raises(fastslow.InputError, match="expected \\(4, 128\\)"):
        agent.run_step(20, speed=0.0, target_point=(1.0, 0.0))
