"""The grasp synthesiser's settings and acceptance criteria."""

from __future__ import annotations

from dataclasses import dataclass

from service.training.synth.grasps.force_closure import FRICTION

MAX_PENETRATION_M = 0.002  # deepest point of an accepted hand inside the object
CONTACT_M = 0.001  # a vertex this close to the surface touches it (DESIGN §7)


@dataclass
class GraspSynthConfig:
    """Settings of the grasp synthesiser: batch and round sizes, optimiser steps, rates and loss weights, the
    acceptance criteria, the pre-shape mix."""

    candidates: int = 48  # hands optimised together per round
    max_rounds: int = 4  # rounds per object at most (stops early once ``per_object`` are accepted)
    iterations: int = 70
    relax_steps: int = 8
    close_steps: int = 24
    lr_orient: float = 0.02
    lr_transl: float = 0.003
    lr_params: float = 0.04
    w_pen: float = 3e4
    w_contact: float = 3e3
    w_inner: float = 150.0
    w_opposition: float = 1.0
    w_balance: float = 1.0
    w_self: float = 3e3
    w_prior: float = 0.05
    grid_cells: int = 60
    max_penetration: float = MAX_PENETRATION_M
    contact: float = CONTACT_M
    friction: float = FRICTION
    shape_weights: tuple[float, ...] = (0.4, 0.2, 0.2, 0.2)
    rotate_yaw: bool = True
