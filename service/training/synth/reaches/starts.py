"""The candidates of a solver run: targets (gender, betas, wrist height, arm direction in the reachable band) and,
per target, several starting poses from a style library (stand, stretch, tiptoe, stoop, squat, kneel on one or
both knees, lunge; a rest style for the other arm; relaxed finger curls). A start doubles as its style's prior."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.bodies.hand_poses import curl_pose
from service.core.bodies.hand_poses import mirror as mirror_hand_pose
from service.core.bodies.joints import RIGHT_HAND_JOINTS, WRIST, mirror_axis_angle
from service.training.synth.reaches.config import (
    ARM_STYLES,
    GENDERS,
    HEIGHT_RANGE,
    NUM_BODY,
    STYLES,
    ReachSynthConfig,
)
from service.training.synth.reaches.kit import body_kit

R_WRIST = WRIST["right"]


def elevation_band(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reachable elevation (degrees above horizontal) of the wrist->elbow direction for a wrist height h."""
    hs = np.array([0.05, 0.4, 0.8, 1.3, 1.7, 2.0])
    lo = np.array([25.0, 0.0, -35.0, -55.0, -75.0, -85.0])
    hi = np.array([85.0, 75.0, 55.0, 35.0, 10.0, -25.0])
    return np.interp(h, hs, lo), np.interp(h, hs, hi)


def sample_directions(rng: np.random.Generator, h: np.ndarray) -> np.ndarray:
    """Wrist->elbow unit vectors for right-arm reaches at heights h (canonical frame, body facing +z)."""
    lo, hi = elevation_band(h)
    elev = np.deg2rad(rng.uniform(lo, hi))
    # azimuth of the horizontal part, measured from -z (straight back to the body) towards -x (the right side)
    straight = rng.random(len(h)) < 0.5
    az = np.where(straight, rng.normal(0.0, 3.0, len(h)), rng.uniform(-30.0, 55.0, len(h)))
    az = np.deg2rad(az)
    c = np.cos(elev)
    return np.stack([-c * np.sin(az), np.sin(elev), -c * np.cos(az)], 1)


def _style_weights(h: float) -> np.ndarray:
    """Probability of each style in STYLES for a target height."""
    table = {  # height -> weights of stand, stretch, tiptoe, stoop, squat, kneel_one, kneel_two, lunge
        0.05: (0, 0, 0, 3, 3, 3, 2, 1),
        0.4: (0, 0, 0, 3, 3, 3, 2, 2),
        0.7: (1, 0, 0, 3, 2, 2, 1, 2),
        1.0: (4, 0, 0, 2, 0.5, 0.5, 0.2, 1.5),
        1.3: (4, 1, 0, 0.5, 0, 0, 0, 1),
        1.6: (3, 3, 1, 0, 0, 0, 0, 0.5),
        1.9: (0.5, 3, 3, 0, 0, 0, 0, 0),
        2.0: (0, 2, 4, 0, 0, 0, 0, 0),
    }
    hs = np.array(list(table))
    w = np.array([np.interp(h, hs, np.array(list(table.values()))[:, k]) for k in range(len(STYLES))])
    return w / w.sum()


def _u(rng: np.random.Generator, a: float, b: float) -> float:
    return float(rng.uniform(a, b))


def _start_pose(rng: np.random.Generator, style: str, arm_style: str, h: float) -> tuple[np.ndarray, dict]:
    """A starting (and prior) pose [22,3] (row 0 global orient) for a style, and the style's flags."""
    p = np.zeros((NUM_BODY, 3))
    flags = {"flat_feet": (1.0, 1.0), "kneel": (0.0, 0.0), "prior": 1.0}

    def set_r(j: int, v: list[float]) -> None:  # right-side joint j and, given separately, its mirror
        p[j] = v

    def set_l(j: int, v: list[float]) -> None:
        p[j] = mirror_axis_angle(v)

    spine = [3, 6, 9]
    if style in ("stand", "stretch", "tiptoe"):
        for j in spine:
            p[j] = [_u(rng, -0.12, 0.08), _u(rng, -0.1, 0.1), _u(rng, -0.08, 0.08)]
        for side, js in ((set_r, (2, 5, 8)), (set_l, (1, 4, 7))):
            side(js[0], [_u(rng, -0.15, 0.05), _u(rng, -0.15, 0.15), _u(rng, -0.15, 0.0)])
            side(js[1], [_u(rng, 0.0, 0.15), 0, 0])
            side(js[2], [_u(rng, -0.05, 0.1), 0, 0])
        if style == "tiptoe":
            for j in (7, 8):
                p[j, 0] = _u(rng, 0.45, 0.8)
            for j in (10, 11):
                p[j, 0] = _u(rng, -0.6, -0.35)
            flags["flat_feet"] = (0.0, 0.0)
        if style in ("stretch", "tiptoe"):
            p[14] = [0, _u(rng, -0.1, 0.1), _u(rng, -0.45, -0.2)]
            for j in spine:
                p[j, 0] = _u(rng, -0.15, 0.02)
    elif style == "stoop":
        bend = _u(rng, 0.5, 1.3) if h > 0.4 else _u(rng, 1.0, 1.5)
        knee = _u(rng, 0.0, 0.5)
        p[0, 0] = bend
        for j in spine:
            p[j, 0] = _u(rng, 0.05, 0.3)
        for side, js in ((set_r, (2, 5, 8)), (set_l, (1, 4, 7))):
            side(js[0], [-bend - knee * 0.5 + _u(rng, -0.1, 0.1), _u(rng, -0.1, 0.1), _u(rng, -0.2, 0.0)])
            side(js[1], [knee, 0, 0])
            side(js[2], [-knee * 0.5, 0, 0])
    elif style == "squat":
        depth = _u(rng, 0.6, 1.0)
        heels_up = rng.random() < 0.5
        p[0, 0] = _u(rng, 0.3, 0.8)
        for j in spine:
            p[j, 0] = _u(rng, 0.05, 0.3)
        spread = _u(rng, -0.5, -0.15)
        for side, js in ((set_r, (2, 5, 8, 11)), (set_l, (1, 4, 7, 10))):
            side(js[0], [-2.1 * depth - p[0, 0] * 0.5, _u(rng, -0.3, 0.1), spread])
            side(js[1], [2.3 * depth, 0, 0])
            side(js[2], [(0.3 if heels_up else -0.4) * depth, 0, 0])
            if heels_up:
                side(js[3], [-0.5, 0, 0])
        if heels_up:
            flags["flat_feet"] = (0.0, 0.0)
    elif style in ("kneel_one", "kneel_two"):
        down_right = rng.random() < 0.5
        p[0, 0] = _u(rng, 0.1, 0.6)
        for j in spine:
            p[j, 0] = _u(rng, 0.05, 0.35)
        legs = ((set_r, (2, 5, 8, 11), True), (set_l, (1, 4, 7, 10), False))
        for side, js, is_right in legs:
            down = style == "kneel_two" or is_right == down_right
            if down:
                side(js[0], [-p[0, 0] * 0.9 + _u(rng, -0.3, 0.1), _u(rng, -0.1, 0.1), _u(rng, -0.15, 0.0)])
                side(js[1], [_u(rng, 1.5, 1.8), 0, 0])
                side(js[2], [_u(rng, -0.1, 0.4), 0, 0])
                side(js[3], [_u(rng, -0.8, -0.4), 0, 0])
            else:
                side(js[0], [-1.5 - p[0, 0] * 0.7, _u(rng, -0.1, 0.2), _u(rng, -0.3, 0.0)])
                side(js[1], [_u(rng, 1.4, 1.8), 0, 0])
                side(js[2], [_u(rng, -0.4, -0.1), 0, 0])
        kr = style == "kneel_two" or down_right
        kl = style == "kneel_two" or not down_right
        flags["kneel"] = (float(kl), float(kr))  # (left, right)
        flags["flat_feet"] = (0.0 if kl else 1.0, 0.0 if kr else 1.0)
    elif style == "lunge":
        right_front = rng.random() < 0.5
        p[0, 0] = _u(rng, 0.1, 0.6)
        for j in spine:
            p[j, 0] = _u(rng, 0.0, 0.3)
        for side, js, is_right in ((set_r, (2, 5, 8, 11), True), (set_l, (1, 4, 7, 10), False)):
            if is_right == right_front:
                side(js[0], [-1.0 - p[0, 0], _u(rng, -0.1, 0.1), _u(rng, -0.2, 0.0)])
                side(js[1], [_u(rng, 0.7, 1.3), 0, 0])
                side(js[2], [-0.3, 0, 0])
            else:
                side(js[0], [_u(rng, 0.0, 0.4) - p[0, 0], 0, _u(rng, -0.15, 0.0)])
                side(js[1], [_u(rng, 0.1, 0.6), 0, 0])
                side(js[2], [0.2, 0, 0])
                side(js[3], [-0.4, 0, 0])
        back_right = not right_front
        flags["flat_feet"] = (1.0 if back_right else 0.3, 0.3 if back_right else 1.0)
    # head roughly towards the target: chin down for low targets, up for high ones
    p[12, 0] = _u(rng, -0.1, 0.3) if h < 1.2 else _u(rng, -0.4, 0.0)
    p[15, 0] = _u(rng, -0.1, 0.3) if h < 1.2 else _u(rng, -0.3, 0.0)
    # the reaching (right) arm: forward and roughly towards the target height
    raise_ = np.interp(h, [0.05, 1.0, 1.5, 2.0], [1.3, 0.6, -0.4, -1.3])
    set_r(17, [_u(rng, -0.4, 0.4), _u(rng, 0.6, 1.2), raise_ + _u(rng, -0.2, 0.2)])
    set_r(19, [_u(rng, -0.3, 0.3), _u(rng, 0.1, 0.8), 0])
    set_r(21, [_u(rng, -0.3, 0.3), _u(rng, -0.2, 0.2), _u(rng, -0.3, 0.3)])
    # the other (left) arm's rest style, written as right-side values and mirrored
    if arm_style == "hang":
        arm = ([_u(rng, -0.3, 0.3), _u(rng, -0.2, 0.3), _u(rng, 1.15, 1.4)], [_u(rng, -0.2, 0.2), _u(rng, 0.1, 0.6), 0])
    elif arm_style == "bent":  # hanging, forearm forward in front of the belly
        arm = ([_u(rng, -0.3, 0.2), _u(rng, 0.0, 0.4), _u(rng, 1.15, 1.4)], [_u(rng, -0.3, 0.3), _u(rng, 1.0, 1.7), 0])
    elif arm_style == "forward":
        arm = ([_u(rng, -0.4, 0.4), _u(rng, 0.5, 1.1), _u(rng, 0.6, 1.1)], [_u(rng, -0.3, 0.3), _u(rng, 0.3, 1.2), 0])
    elif arm_style == "balance":
        arm = ([_u(rng, -0.4, 0.4), _u(rng, -0.4, 0.3), _u(rng, 0.5, 0.9)], [_u(rng, -0.3, 0.3), _u(rng, 0.1, 0.7), 0])
    else:  # thigh: hanging forward towards the thigh or knee
        arm = ([_u(rng, -0.3, 0.3), _u(rng, 0.3, 0.8), _u(rng, 1.0, 1.35)], [_u(rng, -0.2, 0.2), _u(rng, 0.1, 0.5), 0])
    set_l(16, arm[0])
    set_l(18, arm[1])
    # where the resting upper arm points in the world (gravity-aware: a hanging arm hangs also when bending over)
    e, a = {"hang": ((70, 88), (0, 90)), "bent": ((70, 88), (0, 90)), "forward": ((35, 65), (60, 100)),
            "thigh": ((60, 80), (50, 90)), "balance": ((25, 50), (-20, 30))}[arm_style]
    e, a = np.deg2rad(_u(rng, *e)), np.deg2rad(_u(rng, *a))
    flags["rest_dir"] = (np.cos(e) * np.cos(a), -np.sin(e), np.cos(e) * np.sin(a))
    set_l(20, [_u(rng, -0.3, 0.3), _u(rng, -0.2, 0.2), _u(rng, -0.2, 0.4)])
    set_l(13, [0, _u(rng, -0.1, 0.1), _u(rng, -0.05, 0.1)])
    return p, flags


@dataclass
class Batch:
    """Candidates (targets x starts) of one solver run; numpy arrays with a leading candidate axis."""

    gender: np.ndarray        # [N] 0 female / 1 male
    betas: np.ndarray         # [N,10]
    height: np.ndarray        # [N]
    direction: np.ndarray     # [N,3]
    start: np.ndarray         # [N,22,3]
    hand_pose: np.ndarray     # [N,90] left then right
    flat_feet: np.ndarray     # [N,2] left, right
    kneel: np.ndarray         # [N,2]
    style: np.ndarray         # [N]
    arm_style: np.ndarray     # [N]
    target: np.ndarray        # [N] target index within the batch
    extension: np.ndarray     # [N] wanted shoulder-wrist distance as a fraction of the arm's length
    rest_dir: np.ndarray      # [N,3] wanted direction of the resting (left) upper arm, shoulder -> elbow


def _relaxed_hand(rng: np.random.Generator, hand_joints: np.ndarray) -> np.ndarray:
    """A relaxed right-hand pose [45]: the fingers curled a random amount, more towards the little finger."""
    s = rng.uniform(0.15, 0.9)
    long = tuple(np.array([0.35, 0.45, 0.3]) * s * rng.uniform(0.8, 1.2, 3))
    return curl_pose(hand_joints, {"index": long, "middle": tuple(np.array(long) * 1.1),
                                   "ring": tuple(np.array(long) * 1.2), "pinky": tuple(np.array(long) * 1.3),
                                   "thumb": (0.1 * s, 0.2 * s, 0.2 * s)}, adduct=0.3)


def sample_batch(rng: np.random.Generator, cfg: ReachSynthConfig) -> Batch:
    """``cfg.targets_per_batch`` targets with ``cfg.starts_per_target`` starts each."""
    t, k = cfg.targets_per_batch, cfg.starts_per_target
    gender = rng.integers(0, 2, t)
    betas = np.clip(rng.standard_normal((t, 10)), -cfg.betas_clip, cfg.betas_clip)
    height = rng.uniform(*HEIGHT_RANGE, t)
    direction = sample_directions(rng, height)
    extension = rng.uniform(0.55, 0.95, t)
    starts, hands, flat, kneel, style, arm_style, rest_dir = [], [], [], [], [], [], []
    for i in range(t):
        kit = body_kit(GENDERS[gender[i]])
        rj = kit.rest_joints(betas[i:i + 1])[0]
        rh = _relaxed_hand(rng, rj[[R_WRIST, *RIGHT_HAND_JOINTS]])
        lh = mirror_hand_pose(_relaxed_hand(rng, rj[[R_WRIST, *RIGHT_HAND_JOINTS]]))
        w = _style_weights(height[i])
        chosen = rng.choice(len(STYLES), size=k, p=w)
        for s in chosen:
            a = int(rng.integers(len(ARM_STYLES)))
            p, fl = _start_pose(rng, STYLES[s], ARM_STYLES[a], height[i])
            starts.append(p)
            hands.append(np.concatenate([lh, rh]))
            flat.append(fl["flat_feet"])
            kneel.append(fl["kneel"])
            rest_dir.append(fl["rest_dir"])
            style.append(s)
            arm_style.append(a)
    rep = np.repeat(np.arange(t), k)
    return Batch(gender[rep], betas[rep], height[rep], direction[rep], np.array(starts), np.array(hands),
                 np.array(flat, dtype=float), np.array(kneel, dtype=float), np.array(style), np.array(arm_style),
                 rep, extension[rep], np.array(rest_dir))
