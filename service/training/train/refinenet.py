"""Training RefineNet on perturbed synthesised grasps: the network learns to bring a noisy grasp back to its GT.

Inputs are the GT grasps (rotation-augmented as CGrasp's, :mod:`~service.training.train.grasp_tensors`) with noise on
the root rotation (a random axis, angle ~ N(0, σ_r)), on every finger joint (a random rotation of angle ~ N(0, σ_f)
composed onto it) and on the translation (N(0, σ_t) per axis), each sample's noise scaled by a factor drawn in [0.25,
1.5] so small and large errors are both seen. The reference's perturbation model is not published (research notes §5.1,
UNVERIFIED); this one covers the errors a CGrasp sample shows. RefineNet then runs its 3 iterations exactly as at
inference (h2o recomputed from the re-posed hand against the object points before iterations 2 and 3, unsigned), and the
losses are the notes' (GrabNet's RefineNet): h2o 35λ·w^0.4, vertices 20λ·w^0.4, edges 10λ, plus the signed o2h and
penetration terms of :func:`service.training.train.common.grasp_losses`, which reward contact and penalise penetration.
Adam lr 1e-3, ReduceLROnPlateau and early stopping on a fixed, seeded validation set.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.nn import functional as F

from service.core import rotations
from service.core.nets.refinenet import RefineNet, load_refinenet
from service.training.synth.grasps.hand_kit import HAND_ASSET
from service.training.train.common import (
    GraspNetTrainResult,
    grasp_losses,
    grasp_training_data,
    run_epochs,
    ship_best,
    training_card,
)
from service.training.train.grasp_tensors import (
    GraspTensors,
    HandLayer,
    contact_weights,
    gather_points,
    nearest_indices,
)


@dataclass
class RefineNetTrainConfig:
    """Hyper-parameters of a RefineNet training run (recorded on the model card)."""

    data_dir: str = "datasets/grasps"
    val_data_dir: str | None = None  # the validation split's set (None: ``data_dir``'s own)
    epochs: int = 300
    time_limit_min: float | None = 12.0
    seed: int = 4815
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.0
    patience: int = 15
    lr_patience: int = 6
    n_iters: int = 3
    sigma_root_deg: float = 8.0
    sigma_finger_deg: float = 10.0
    sigma_transl_m: float = 0.01
    n_rotations: int = 48  # shares the CGrasp cache when equal
    rotation_mode: str = "mixed"
    contact_boost: float = 1.0
    o2h_weight: float = 0.5  # relative to the CGrasp weight of the signed o2h term
    pen_weight: float = 20.0
    val_rotations: int = 2
    head_lr_scale: float = 0.02
    init_from: str | None = None  # continue from these weights (an earlier run's checkpoint)
    grad_clip: float = 1.0


def _random_rotations(n: int, sigma_rad: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """n rotations about random axes with angles ~ N(0, sigma) (sigma [n] or [n, j]) → [..., 3, 3]."""
    shape = sigma_rad.shape
    axis = F.normalize(torch.randn(*shape, 3, generator=gen), dim=-1)
    angle = torch.randn(*shape, generator=gen) * sigma_rad
    return rotations.axis_angle_to_matrix(axis * angle[..., None])


def perturb(batch: dict[str, torch.Tensor], cfg: RefineNetTrainConfig, gen: torch.Generator
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy copies (rotmats [B,16,3,3], transl [B,3]) of the batch's GT grasp."""
    rot, tr = batch["rotmats"], batch["transl"]
    b = rot.shape[0]
    scale = 0.25 + 1.25 * torch.rand(b, generator=gen)
    r_root = _random_rotations(b, torch.deg2rad(torch.tensor(cfg.sigma_root_deg)) * scale, gen)
    r_fing = _random_rotations(b, (torch.deg2rad(torch.tensor(cfg.sigma_finger_deg)) * scale)[:, None].expand(b, 15),
                               gen)
    noisy = torch.cat([(r_root @ rot[:, 0])[:, None], rot[:, 1:] @ r_fing], dim=1)
    t = tr + torch.randn(b, 3, generator=gen) * cfg.sigma_transl_m * scale[:, None]
    return noisy, t


class RefineNetTrainer:
    """The data, the hand layer, the network and its optimiser; ``step`` / ``validate``."""

    def __init__(self, cfg: RefineNetTrainConfig, train: GraspTensors, val: GraspTensors, hand: HandLayer) -> None:
        self.cfg, self.train, self.val, self.hand = cfg, train, val, hand
        self.w_v = contact_weights(train)
        torch.manual_seed(cfg.seed)
        self.net = RefineNet(n_hand_verts=hand.n_verts, n_iters=cfg.n_iters)
        with torch.no_grad():  # start as the identity map: the updates are additive in raw 6D / metres
            for head in (self.net.out_p, self.net.out_t):
                head.weight.mul_(0.01)
                head.bias.zero_()
        if cfg.init_from:
            load_refinenet(cfg.init_from, module=self.net)
        # The heads' outputs are added to the pose (raw 6D) and translation (metres): Adam moves every weight by about
        # lr per step, so a 512-wide head would jump by ~512·lr; the heads learn at a fraction of the rate.
        heads = [p for m in (self.net.out_p, self.net.out_t) for p in m.parameters()]
        body = [p for n, p in self.net.named_parameters() if not n.startswith(("out_p.", "out_t."))]
        self.opt = torch.optim.Adam([{"params": body}, {"params": heads, "lr": cfg.lr * cfg.head_lr_scale}],
                                    lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(self.opt, "min", patience=cfg.lr_patience, factor=0.5)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        n, k = len(val), min(cfg.val_rotations, val.n_rotations)
        vg = torch.Generator().manual_seed(cfg.seed + 1)
        self.val_idx = torch.arange(n).repeat_interleave(k)
        self.val_k = torch.randint(0, val.n_rotations, (n * k,), generator=vg)
        self.val_batches = []
        for s in range(0, len(self.val_idx), cfg.batch_size):
            batch = val.batch(self.val_idx[s:s + cfg.batch_size], self.val_k[s:s + cfg.batch_size], hand.j0)
            batch["noisy"] = perturb(batch, cfg, vg)
            self.val_batches.append(batch)

    def refine(self, batch: dict[str, torch.Tensor], noisy: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """RefineNet's forward (``n_iters`` additive steps, h2o recomputed from the re-posed hand before each later
        one) with the hand posed from rotation matrices and nearest points found by kd-trees; → vertices."""
        rot, tr = noisy
        b = rot.shape[0]
        pose6d = rotations.matrix_to_cgrasp_6d(rot).reshape(b, 96)
        verts = self.hand(rot, tr)
        for _ in range(self.cfg.n_iters):
            ih, _ = nearest_indices(verts, batch["points"])
            h2o = (verts - gather_points(batch["points"], ih)).norm(dim=-1)
            pose6d, tr = self.net.step(h2o, pose6d, tr)
            verts = self.hand(rotations.cgrasp_6d_to_matrix(pose6d.reshape(b, 16, 6)), tr)
        return verts

    def losses(self, batch: dict[str, torch.Tensor], verts: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        lam = 1.0 - 0.005
        terms = grasp_losses(verts, batch, self.hand, self.w_v.pow(0.4), contact_boost=cfg.contact_boost,
                             pen_weight=cfg.pen_weight, lam=lam)
        terms["mesh_rec"] = terms["mesh_rec"] * (20 / 35)
        terms["edge"] = terms["edge"] * (10 / 30)
        terms["dist_o"] = terms["dist_o"] * cfg.o2h_weight
        terms["total"] = sum(terms.values())
        return terms

    def step(self, idx: torch.Tensor) -> dict[str, float]:
        self.net.train()
        k = torch.randint(0, self.train.n_rotations, (len(idx),), generator=self.gen)
        batch = self.train.batch(idx, k, self.hand.j0)
        verts = self.refine(batch, perturb(batch, self.cfg, self.gen))
        terms = self.losses(batch, verts)
        self.opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.grad_clip)
        self.opt.step()
        return {k: float(v.detach()) for k, v in terms.items()}

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Validation losses and the mean vertex error (mm) and penetration proxies before and after refinement."""
        self.net.eval()
        sums: dict[str, float] = {}
        n = 0
        for batch in self.val_batches:
            verts = self.refine(batch, batch["noisy"])
            before = self.hand(*batch["noisy"])
            terms = self.losses(batch, verts)
            extra = {
                "verr_before_mm": (before - batch["verts"]).norm(dim=-1).mean() * 1000,
                "verr_after_mm": (verts - batch["verts"]).norm(dim=-1).mean() * 1000,
            }
            for name, v in {**terms, **extra}.items():
                sums[name] = sums.get(name, 0.0) + float(v) * len(verts)
            n += len(verts)
        return {f"val_{k}": v / n for k, v in sums.items()}


HISTORY_KEYS = ("epoch", "lr", "train_total", "val_total", "val_mesh_rec", "val_dist_h", "val_verr_before_mm",
                "val_verr_after_mm", "elapsed_s")


def train_refinenet(cfg: RefineNetTrainConfig, out_path: str | Path, *, command: str = "",
                    train_split: str = "train", val_split: str = "val",
                    show_progress: bool = True) -> GraspNetTrainResult:
    """Train, early-stop on the validation loss, save the best weights (float16) and a model card beside them."""

    t0 = time.perf_counter()
    layer, _, train, val = grasp_training_data(cfg, train_split, val_split, show_progress)
    trainer = RefineNetTrainer(cfg, train, val, layer)
    run = run_epochs(
        trainer, cfg, out_path, len(train), t0, desc="refinenet", show_progress=show_progress,
        step=lambda idx, epoch: trainer.step(idx),
        postfix=lambda agg, val: dict(loss=f"{agg['total']:.4f}", val=f"{val['val_total']:.4f}",
                                      err=f"{val['val_verr_before_mm']:.1f}->{val['val_verr_after_mm']:.1f}mm"),
        shown=lambda rec: {k: v for k, v in rec.items() if k in HISTORY_KEYS})
    out, sha, final_val = ship_best(trainer, run.best_state, out_path, load_refinenet)
    wall = time.perf_counter() - t0
    card = training_card(
        cfg, out, sha, train, val, command, run.best_epoch, run.epochs_run, wall, final_val, run.history, HISTORY_KEYS,
        what=(f"RefineNet (GrabNet's layout, 57 keys; input sized for the {layer.n_verts}-vertex {HAND_ASSET} "
              f"hand: bn1 [{layer.n_verts}], rb1 fc1 [256, {layer.n_verts + 99}]): 3 additive refinement "
              "iterations of a MANO grasp from its unsigned hand-to-object distances"),
        storage="float16 state_dict (loads into float32 through service.core.nets.refinenet.load_refinenet)")
    card_path = out.with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return GraspNetTrainResult(str(out), str(card_path), run.best_epoch, run.epochs_run, wall, final_val,
                               run.history)
