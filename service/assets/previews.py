"""Preview PNGs of the stand-in bodies and hands, rendered by the project's renderer (``service.core.render``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from service.core.bodies import assets as body_assets
from service.core.bodies import hand_poses
from service.core.bodies.models import ManoHand, SmplxBody
from service.core.render import PALETTE, MeshItem, render_png


def fist_pose(side: str = "right", standin_dir: Path = body_assets.STANDIN_DIR) -> np.ndarray:
    """The stand-in's closed fist [45] for one side (computed on the right hand, mirrored for the left)."""
    hand = ManoHand(body_assets.find("standin-mano-right", standin_dir=standin_dir))
    joints = hand().joints[0, :16].detach().numpy().astype(np.float64)
    pose = hand_poses.fist_pose(joints)
    return hand_poses.mirror(pose) if side == "left" else pose


def reaching_pose(standin_dir: Path = body_assets.STANDIN_DIR) -> dict[str, np.ndarray]:
    """Right arm reaching forward and a little down, left arm lowered, slight forward lean and knee bend."""
    body = np.zeros((21, 3))
    body[2] = (0.12, 0.0, 0.0)  # spine1 leans forward
    body[5] = (0.1, 0.0, 0.0)  # spine2
    body[16] = (0.0, 1.2, -0.35)  # right shoulder: arm forward and down
    body[18] = (0.0, 0.25, 0.0)  # right elbow, slightly bent
    body[15] = (0.0, 0.0, -1.2)  # left shoulder: arm down
    body[17] = (0.0, -0.2, 0.0)  # left elbow
    body[3] = (0.25, 0.0, 0.0)  # left knee
    body[4] = (0.25, 0.0, 0.0)  # right knee
    body[0] = (-0.25, 0.0, 0.0)  # left hip
    body[1] = (-0.25, 0.0, 0.0)  # right hip
    right = fist_pose("right", standin_dir) * 0.5
    return {"body_pose": body.reshape(63), "right_hand_pose": right}


def render_previews(out_dir: Path, standin_dir: Path = body_assets.STANDIN_DIR, size: int = 360) -> list[Path]:
    out_dir = Path(out_dir)
    written = []
    views = ("front", "left", "front_right")
    for gender in ("neutral", "female", "male"):
        body = SmplxBody(body_assets.find(f"standin-smplx-{gender}", standin_dir=standin_dir))
        for name, betas in (("beta0", 0.0), ("beta1_plus2", 2.0), ("beta1_minus2", -2.0)):
            b = torch.zeros(1, 10)
            b[0, 0] = betas
            v = body(betas=b).vertices[0].detach().numpy()
            p = out_dir / f"{gender}_{name}.png"
            render_png([MeshItem(v, body.faces, PALETTE["body"])], p, size=size, views=views)
            written.append(p)
        # beta1 = -2, 0, +2 side by side at one scale, so the change of stature shows
        bodies = []
        for k, b1 in enumerate((-2.0, 0.0, 2.0)):
            b = torch.zeros(1, 10)
            b[0, 0] = b1
            v = body(betas=b).vertices[0].detach().numpy().copy()
            v[:, 1] -= v[:, 1].min()
            v[:, 0] += (k - 1) * 1.2
            bodies.append(MeshItem(v, body.faces, PALETTE["body"]))
        p = out_dir / f"{gender}_beta1_range.png"
        render_png(bodies, p, size=2 * size, views=("front",))
        written.append(p)
        if gender == "neutral":
            pose = {k: torch.as_tensor(v, dtype=torch.float32)[None] for k, v in reaching_pose(standin_dir).items()}
            v = body(**pose).vertices[0].detach().numpy()
            p = out_dir / "neutral_reaching.png"
            render_png([MeshItem(v, body.faces, PALETTE["body"])], p, size=size, views=views)
            written.append(p)
    hand_views = ("top", (0.0, -1.0, 0.0), "front", (0.4, -0.5, 0.75))
    for side in ("right", "left"):
        hand = ManoHand(body_assets.find(f"standin-mano-{side}", standin_dir=standin_dir))
        for name, pose in (("flat", np.zeros(45)), ("fist", fist_pose(side, standin_dir))):
            v = hand(hand_pose=torch.as_tensor(pose, dtype=torch.float32)[None]).vertices[0].detach().numpy()
            p = out_dir / f"mano_{side}_{name}.png"
            render_png([MeshItem(v, hand.faces, PALETTE["hand"])], p, size=280, views=hand_views)
            written.append(p)
    return written
