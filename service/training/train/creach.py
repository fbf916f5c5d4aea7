"""Training of CReach on the synthetic reaching bodies (``datasets/reaches``), research notes CReach §2.6–2.7.

Losses, per batch, with the notes' weights (§2.6), computed on a vertex subset of the stand-in SMPL-X (the
simplified body, both hands thinned, the soles: ~900 of 13,718 vertices) by :class:`SubsetSkinner`, exact for the
stand-in, with each sample's own gender and betas:

- vertices: L1 over the subset (5; 8 after epoch 3), pose: MSE over the 55 rotation matrices (10), translation: L1
  on ``transl`` relative to the wrist (10), reaching-hand vertices: L1 on the subset's vertices of the reaching hand
  (10; 15 from epoch 5), arm direction: L1 between unit wrist→elbow vectors (5), KL to N(0, I) (``kl_weight``);
- two more terms the notes do not have, because the network is asked for a wrist position and a floor: the
  reaching wrist joint's L1 distance to its target (0, h, 0) (``wrist_weight``) and the lowest subset vertex's
  height above y = 0 (``floor_weight``).

Model selection (and early stopping, and the LR plateau schedule) use a validation score of **prior** samples, as
the network is used: z ~ N(0, I) decoded with the validation conditions, arm-direction error (degrees) plus wrist
error (cm). The best epoch is saved as float16 (``save_checkpoint``) at once, so a usable ``creach.pt`` exists after
the first epoch; the model card is written at the end with figures measured on the reloaded file.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from service.core import rotations
from service.core.bodies.joints import ELBOW, WRIST
from service.core.bodies.kinematics import SubsetSkinner
from service.core.bodies.registry import BodyModels
from service.core.checksums import sha256_file
from service.core.nets import creach
from service.core.nets.checkpoints import save_checkpoint
from service.core.paths import DATASETS_DIR
from service.training.synth.reaches import GENDERS, load_split, trunk_lean_deg

DEFAULT_DATA = DATASETS_DIR / "reaches"


@dataclass
class CReachTrainConfig:
    """Hyper-parameters (notes §2.7 unless said otherwise)."""

    batch_size: int = 256
    lr: float = 1e-3
    max_epochs: int = 300
    patience: int = 14  # epochs without a better validation score (notes: 16)
    lr_patience: int = 5  # ReduceLROnPlateau patience (notes: 8, for runs of hundreds of epochs)
    lr_factor: float = 0.2
    seed: int = 3407
    kl_weight: float = 1e-2  # notes: 5e-4; a larger weight keeps prior samples close to the data
    vertex_weight: tuple[float, float] = (5.0, 8.0)  # before / after epoch 3
    pose_weight: float = 10.0
    trans_weight: float = 10.0
    hand_weight: tuple[float, float] = (10.0, 15.0)  # before / from epoch 5
    direction_weight: float = 5.0
    wrist_weight: float = 10.0
    floor_weight: float = 5.0
    global_pose_weight: float = 0.0  # MSE of the joints' global (chained) rotations
    identity_init: bool = True  # start the pose head at identity rotations (see init_near_identity)
    time_limit_min: float | None = None
    val_seed: int = 0
    max_lean_deg: float | None = None  # train and validate only on records whose trunk leans at most this far ...
    min_com_margin_m: float | None = None  # ... and whose centre of mass lies this far inside their support


def loss_vertex_ids(bodies: BodyModels, asset: str = "standin-smplx-female") -> dict[str, np.ndarray]:
    """The training vertex subset and, inside it, the positions of each hand's vertices."""
    ann = bodies.annotations(asset)["smplx"]
    rh = np.asarray(ann["right_hand_vertices"])[::10]
    lh = np.asarray(ann["left_hand_vertices"])[::10]
    feet = np.asarray(ann["feet_vertices"])[::20]
    ids = np.unique(np.concatenate([np.asarray(ann["simplified_vertices"]), rh, lh, feet]))
    where = {v: i for i, v in enumerate(ids)}
    return {"ids": ids, "right": np.array([where[v] for v in rh]), "left": np.array([where[v] for v in lh])}


def make_skinner(bodies: BodyModels) -> tuple[SubsetSkinner, dict[str, np.ndarray]]:
    """A female/male (gender codes 0/1 of the dataset) subset skinner of the stand-in SMPL-X."""
    sub = loss_vertex_ids(bodies)
    models = [bodies.get(f"standin-smplx-{g}").model for g in GENDERS]
    return SubsetSkinner(models, sub["ids"]), sub


@dataclass
class ReachTensors:
    """One split as training tensors (canonical frame)."""

    rotmats: torch.Tensor  # [N,55,3,3]
    transl: torch.Tensor  # [N,3]
    transl_rel: torch.Tensor  # [N,3]
    wrist: torch.Tensor  # [N,3]
    height: torch.Tensor  # [N]
    direction: torch.Tensor  # [N,3]
    betas: torch.Tensor  # [N,10]
    gender: torch.Tensor  # [N] long
    grasp_type: torch.Tensor  # [N] float
    com_margin: torch.Tensor | None = None  # [N] m, the synthesiser's balance margin
    vertices: torch.Tensor | None = None  # [N,S,3] ground-truth loss vertices, precomputed by :func:`attach_vertices`

    def __len__(self) -> int:
        return len(self.height)

    def take(self, idx: torch.Tensor) -> ReachTensors:
        return ReachTensors(**{k: None if getattr(self, k) is None else getattr(self, k)[idx]
                               for k in self.__dataclass_fields__})


@torch.no_grad()
def attach_vertices(data: ReachTensors, skin: SubsetSkinner, batch: int = 1024) -> ReachTensors:
    """Pose the ground-truth loss vertices once (they do not change during training)."""
    parts = []
    for i in range(0, len(data), batch):
        sl = slice(i, i + batch)
        parts.append(skin(data.rotmats[sl], data.betas[sl], data.gender[sl], data.transl[sl])[1])
    data.vertices = torch.cat(parts) if parts else None
    return data


def init_near_identity(net: creach.CReach, mean_transl_rel: torch.Tensor, scale: float = 0.1) -> None:
    """Start the decoder's heads near the data: every joint rotation near the identity (6D bias (1,0,0,0,1,0),
    pose weights scaled by ``scale``) and the translation at its training mean: from PyTorch's default start (random
    rotations) the spine chain settles into twisted solutions (docs/decisions/creach-identity-init.md). The layout is
    unchanged."""
    with torch.no_grad():
        net.dec_pose.weight.mul_(scale)
        net.dec_pose.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]).repeat(creach.N_JOINTS))
        net.dec_trans.bias.copy_(mean_transl_rel)


def load_tensors(root: Path, split: str) -> ReachTensors:
    """Read a split written by ``grasp-service synth reaches`` into float32 tensors."""
    rec = load_split(Path(root), split)
    f = lambda k: torch.as_tensor(np.asarray(rec[k], dtype=np.float32))  # noqa: E731
    aa = f("fullpose").reshape(-1, creach.N_JOINTS, 3)
    return ReachTensors(rotmats=rotations.axis_angle_to_matrix(aa), transl=f("transl"), transl_rel=f("transl_rel"),
                        wrist=f("wrist"), height=f("height"), direction=f("direction"), betas=f("betas"),
                        gender=torch.as_tensor(np.asarray(rec["gender"]), dtype=torch.long),
                        grasp_type=f("grasp_type"), com_margin=f("com_margin"))


@torch.no_grad()
def standing_records(data: ReachTensors, skin: SubsetSkinner, cfg: CReachTrainConfig) -> ReachTensors:
    """The records whose trunk lean (DESIGN §7, :func:`~service.training.synth.reaches.trunk_lean_deg`) and balance
    margin pass ``cfg``'s limits (all of them when it sets none): the synthesiser's own checks, applied to a dataset
    made before it had them."""
    keep = torch.ones(len(data), dtype=torch.bool)
    if cfg.max_lean_deg is not None:
        _, pos, _ = skin.fk(data.rotmats, data.betas, data.gender)
        keep &= torch.as_tensor(trunk_lean_deg(pos.numpy()) <= cfg.max_lean_deg)
    if cfg.min_com_margin_m is not None:
        keep &= data.com_margin >= cfg.min_com_margin_m
    return data if bool(keep.all()) else data.take(torch.nonzero(keep).reshape(-1))


def conditions(b: ReachTensors) -> dict[str, torch.Tensor]:
    return {"wrist_height": b.height, "direction": b.direction, "betas": b.betas, "grasp_type": b.grasp_type}


def encoder_x(b: ReachTensors) -> torch.Tensor:
    return creach.encoder_input(b.rotmats, b.transl_rel, b.height, b.direction, b.betas)


def _side_select(x_right: torch.Tensor, x_left: torch.Tensor, grasp_type: torch.Tensor) -> torch.Tensor:
    m = grasp_type.reshape(-1, *([1] * (x_right.ndim - 1))) > 0.5
    return torch.where(m, x_left, x_right)


def reach_of(joints: torch.Tensor, grasp_type: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(reaching wrist [B,3], unit wrist→elbow [B,3]) of each sample's side."""
    wrist = _side_select(joints[:, WRIST["right"]], joints[:, WRIST["left"]], grasp_type)
    elbow = _side_select(joints[:, ELBOW["right"]], joints[:, ELBOW["left"]], grasp_type)
    d = elbow - wrist
    return wrist, d / (d.norm(dim=-1, keepdim=True) + 1e-8)


def batch_losses(net: creach.CReach, skin: SubsetSkinner, sub: dict[str, np.ndarray], b: ReachTensors,
                 cfg: CReachTrainConfig, epoch: int) -> dict[str, torch.Tensor]:
    """Weighted loss terms of one batch (``total`` is their sum)."""
    out = net(encoder_x(b), conditions(b))
    if b.vertices is not None:
        gt_v = b.vertices
    else:
        with torch.no_grad():
            _, gt_v = skin(b.rotmats, b.betas, b.gender, b.transl)
    pred_t = out["trans"] + b.wrist
    g_rot, pos, rest = skin.fk(out["rotmats"], b.betas, b.gender)
    joints = pos + pred_t[:, None]
    v = skin.skin(g_rot, pos, rest, b.betas, b.gender) + pred_t[:, None]
    wrist, direction = reach_of(joints, b.grasp_type)
    hand_r, hand_l = torch.as_tensor(sub["right"]), torch.as_tensor(sub["left"])
    hand_err = _side_select((v[:, hand_r] - gt_v[:, hand_r]).abs().mean((1, 2)),
                            (v[:, hand_l] - gt_v[:, hand_l]).abs().mean((1, 2)), b.grasp_type)
    q_var = out["std"] ** 2
    kl = 0.5 * (q_var + out["mean"] ** 2 - 1.0 - torch.log(q_var)).sum(1).mean()
    wv = cfg.vertex_weight[1] if epoch > 3 else cfg.vertex_weight[0]
    wh = cfg.hand_weight[1] if epoch >= 5 else cfg.hand_weight[0]
    terms = {
        "vertices": wv * (v - gt_v).abs().mean(),
        "pose": cfg.pose_weight * F.mse_loss(out["rotmats"], b.rotmats),
        "trans": cfg.trans_weight * (out["trans"] - b.transl_rel).abs().mean(),
        "hand": wh * hand_err.mean(),
        "direction": cfg.direction_weight * (direction - b.direction).abs().mean(),
        "wrist": cfg.wrist_weight * (wrist - b.wrist).abs().mean(),
        "floor": cfg.floor_weight * v[..., 1].min(1).values.abs().mean(),
        "kl": cfg.kl_weight * kl,
    }
    if cfg.global_pose_weight > 0:
        with torch.no_grad():
            g_gt = skin.fk(b.rotmats, b.betas, b.gender)[0]
        terms["global_pose"] = cfg.global_pose_weight * F.mse_loss(g_rot, g_gt)
    terms["total"] = sum(terms.values())
    return terms


@torch.no_grad()
def prior_scores(net: creach.CReach, skin: SubsetSkinner, data: ReachTensors, seed: int = 0,
                 batch: int = 1024) -> dict[str, float]:
    """Prior samples (z ~ N(0, I), eval mode) for every condition of ``data``: arm-direction error (deg), wrist
    error (cm), |lowest subset vertex height| (cm), and their ``score`` = direction + wrist."""
    gen = torch.Generator().manual_seed(seed)
    ang, wr, low = [], [], []
    for i in range(0, len(data), batch):
        b = data.take(torch.arange(i, min(i + batch, len(data))))
        out = net.sample(b.height, b.direction, b.betas, b.grasp_type, generator=gen)
        joints, v = skin(out["rotmats"], b.betas, b.gender, out["trans"] + b.wrist)
        wrist, d = reach_of(joints, b.grasp_type)
        ang.append(torch.rad2deg(torch.arccos((d * b.direction).sum(-1).clamp(-1, 1))))
        wr.append((wrist - b.wrist).norm(dim=-1) * 100)
        low.append(v[..., 1].min(1).values.abs() * 100)
    a, w, lo = torch.cat(ang), torch.cat(wr), torch.cat(low)
    right = data.grasp_type < 0.5
    return {"direction_deg": float(a.mean()), "wrist_cm": float(w.mean()), "lowest_cm": float(lo.mean()),
            "direction_deg_right": float(a[right].mean()), "direction_deg_left": float(a[~right].mean()),
            "score": float(a.mean() + w.mean())}


@torch.no_grad()
def recon_loss(net: creach.CReach, skin: SubsetSkinner, sub: dict[str, np.ndarray], data: ReachTensors,
               cfg: CReachTrainConfig, epoch: int, batch: int = 1024) -> float:
    """Mean total training loss on ``data`` in eval mode (posterior samples)."""
    was = net.training
    net.eval()
    tot, n = 0.0, 0
    try:
        for i in range(0, len(data), batch):
            b = data.take(torch.arange(i, min(i + batch, len(data))))
            tot += float(batch_losses(net, skin, sub, b, cfg, epoch)["total"]) * len(b)
            n += len(b)
    finally:
        net.train(was)
    return tot / max(n, 1)


@dataclass
class CReachTrainResult:
    """What a CReach run did: the best epoch, its validation figures, the history, why it stopped."""

    best_epoch: int
    epochs: int
    best_val: dict[str, float]
    history: list[dict] = field(default_factory=list)
    stopped: str = ""
    wall_s: float = 0.0


def train(data_root: Path, out: Path, cfg: CReachTrainConfig | None = None, *, bodies: BodyModels | None = None,
          progress: Callable[[int, int], object] | None = None, log: Callable[[str], None] = print,
          epoch_bar: Callable | None = None) -> CReachTrainResult:
    """Train CReach on ``data_root`` (train + val splits); the best epoch goes to ``out`` (float16), its card to
    ``out.with_suffix('.json')`` is left to :func:`write_card`. ``epoch_bar(total)`` may return a tqdm-like bar."""
    cfg = cfg or CReachTrainConfig()
    t0 = time.monotonic()
    torch.manual_seed(cfg.seed)
    bodies = bodies or BodyModels()
    skin, sub = make_skinner(bodies)
    tr_all, va_all = load_tensors(data_root, "train"), load_tensors(data_root, "val")
    tr = attach_vertices(standing_records(tr_all, skin, cfg), skin)
    va = attach_vertices(standing_records(va_all, skin, cfg), skin)
    log(f"train {len(tr)} / val {len(va)} records (of {len(tr_all)} / {len(va_all)}); {len(sub['ids'])} loss "
        "vertices")
    net = creach.CReach()
    if cfg.identity_init:
        init_near_identity(net, tr.transl_rel.mean(0))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, betas=(0.9, 0.999), eps=1e-8)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=cfg.lr_factor,
                                                       patience=cfg.lr_patience)
    bs = min(cfg.batch_size, len(tr))
    steps = max(len(tr) // bs, 1)  # drop_last, as the reference (and BatchNorm needs > 1 sample)
    gen = torch.Generator().manual_seed(cfg.seed)
    best, best_epoch, since, history, stopped = math.inf, 0, 0, [], "max epochs"
    best_val: dict[str, float] = {}
    for epoch in range(1, cfg.max_epochs + 1):
        net.train()
        perm = torch.randperm(len(tr), generator=gen)
        sums: dict[str, float] = {}
        bar = epoch_bar(steps, epoch) if epoch_bar else None
        for s in range(steps):
            b = tr.take(perm[s * bs:(s + 1) * bs])
            terms = batch_losses(net, skin, sub, b, cfg, epoch)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            opt.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if bar is not None:
                bar.update(1)
                if s % 10 == 0:
                    bar.set_postfix(loss=f"{sums['total'] / (s + 1):.3f}")
        if bar is not None:
            bar.close()
        val = prior_scores(net, skin, va, seed=cfg.val_seed)
        val["recon"] = recon_loss(net, skin, sub, va, cfg, epoch)
        sched.step(val["score"])
        row = {"epoch": epoch, "train": {k: v / steps for k, v in sums.items()}, "val": val,
               "lr": opt.param_groups[0]["lr"], "elapsed_s": time.monotonic() - t0}
        history.append(row)
        improved = val["score"] < best
        if improved:
            best, best_epoch, since, best_val = val["score"], epoch, 0, dict(val)
            save_checkpoint(net, out)
        else:
            since += 1
        log(f"epoch {epoch}: train {row['train']['total']:.4f}, val prior {val['direction_deg']:.2f} deg / "
            f"{val['wrist_cm']:.2f} cm / lowest {val['lowest_cm']:.2f} cm, recon {val['recon']:.4f}"
            f"{' *' if improved else ''}")
        if progress:
            progress(epoch, cfg.max_epochs)
        if since >= cfg.patience:
            stopped = f"early stop (no better validation score for {cfg.patience} epochs)"
            break
        elapsed = time.monotonic() - t0
        per_epoch = elapsed / epoch
        if cfg.time_limit_min is not None and elapsed + per_epoch > cfg.time_limit_min * 60:
            stopped = f"time limit ({cfg.time_limit_min} min)"
            break
    return CReachTrainResult(best_epoch=best_epoch, epochs=len(history), best_val=best_val, history=history,
                       stopped=stopped, wall_s=time.monotonic() - t0)


def write_card(out: Path, result: CReachTrainResult, cfg: CReachTrainConfig, data_root: Path, command: str,
               bodies: BodyModels | None = None) -> dict:
    """The model card beside the checkpoint, with validation figures measured on the reloaded float16 file."""
    bodies = bodies or BodyModels()
    net, _ = creach.load_creach(out)
    skin, _ = make_skinner(bodies)
    va = standing_records(load_tensors(data_root, "val"), skin, cfg)
    figures = prior_scores(net, skin, va, seed=cfg.val_seed)
    manifest = Path(data_root) / "manifest.json"
    card = {
        "what": "CReach cVAE (released layout, research notes §1): SMPL-X reaching body for a wrist height, an arm "
                "direction (wrist→elbow), betas and the side; canonical frame y-up, floor y=0, facing +z",
        "file": out.name,
        "sha256": sha256_file(out),
        "storage": "float16 state_dict (plain mapping, released key names); loads into float32",
        "command": command,
        "data": {"path": str(data_root), "manifest_sha256": sha256_file(manifest) if manifest.is_file() else None},
        "body_model": "standin-smplx (female, male)",
        "seed": cfg.seed,
        "config": asdict(cfg),
        "licence": "Apache-2.0 (trained by this project on its own synthetic data)",
        "training": {"epochs": result.epochs, "best_epoch": result.best_epoch, "stopped": result.stopped,
                     "wall_min": round(result.wall_s / 60, 2), "threads": torch.get_num_threads(),
                     "history": [{"epoch": r["epoch"], "train_total": round(r["train"]["total"], 5),
                                  "val_score": round(r["val"]["score"], 3), "lr": r["lr"]}
                                 for r in result.history]},
        "figures": {"validation_prior_network_only": {k: round(v, 3) for k, v in figures.items()}},
    }
    card_path = out.with_suffix(".json")
    if card_path.is_file():  # keep figures other commands (the eval) measured on this very file
        old = json.loads(card_path.read_text())
        if old.get("sha256") == card["sha256"]:
            card["figures"] = {**old.get("figures", {}), **card["figures"]}
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return card
