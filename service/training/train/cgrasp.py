"""Training CGrasp (and its non-controllable baseline) on the project's synthetic grasps.

Losses and weights are the research notes' (§5.1), over the stand-in hand's vertices, with κ = 0.005, λ = 1 − κ:
KL (κ; with free bits and a linear warm-up, so the latent stays in use), edges 30λ, vertices 35λ (per-vertex
contact weights, :func:`grasp_tensors.contact_weights`, in place of GRAB's ``rhand_weight``), h2o 35λ (weights
w^0.4, raised on the GT contact vertices), signed o2h 30λ (weights 0.1 outside (−5, 10) mm of the GT, 1.5 where
the prediction penetrates), direction 10λ (MSE of unit vectors; off for the baseline), interaction field λ (L1),
plus a penetration term on the predicted hand (vertices behind the nearest object point's normal).

Optimisation: Adam, lr 1e-3, no weight decay, ReduceLROnPlateau on the validation loss, early stopping with
patience 20, the decoder's batch-norm gains on the 4096 BPS channels initialised at 0.02 (the 3 direction channels
at 1) so the direction is not drowned at the start; the layout is unchanged. Where and why this leaves the notes:
docs/decisions/cgrasp-training-recipe.md. Every sample is turned by one of K cached rotations per object
(:mod:`~service.training.train.grasp_tensors`). The baseline is the same network trained with a zero direction
input and no direction loss, as GrabNet is trained without one.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from service.core.bodies.palm import palm_direction
from service.core.nets.cgrasp import N_BPS, CGrasp, load_cgrasp
from service.training.train.common import (
    GraspNetTrainResult,
    grasp_losses,
    grasp_training_data,
    hand_and_annotations,
    run_epochs,
    ship_best,
    training_card,
)
from service.training.train.grasp_tensors import GraspTensors, HandLayer, contact_weights


@dataclass
class CGraspTrainConfig:
    """Hyper-parameters of a CGrasp training run (recorded on the model card)."""

    data_dir: str = "datasets/grasps"
    val_data_dir: str | None = None  # the validation split's set (None: ``data_dir``'s own)
    direction: bool = True  # False: the non-controllable baseline
    epochs: int = 400
    time_limit_min: float | None = 20.0
    seed: int = 4815
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    patience: int = 20
    lr_patience: int = 8
    kl_coef: float = 0.005
    free_bits: float = 0.5  # nats per latent dimension below which the KL is not penalised
    kl_warmup_epochs: int = 10
    bps_gain_init: float = 0.02
    n_rotations: int = 48
    rotation_mode: str = "mixed"
    contact_boost: float = 1.0  # extra h2o weight on GT contact vertices (h2o_GT < 5 mm)
    pen_weight: float = 20.0
    dir_weight: float = 10.0  # × λ (the notes': 1; docs/decisions/cgrasp-training-recipe.md)
    val_rotations: int = 4
    init_from: str | None = None  # continue from these weights (a checkpoint of an earlier run); no KL warm-up then


def _kl_per_dim(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std) ‖ N(0, 1)) per latent dimension, batch-averaged → [latent]."""
    var = std.pow(2).clamp_min(1e-12)
    return (0.5 * (var + mean.pow(2) - 1.0 - var.log())).mean(0)


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.arccos((F.normalize(a, dim=-1) * F.normalize(b, dim=-1)).sum(-1).clamp(-1, 1)))


class CGraspTrainer:
    """Holds the data, the hand layer and the network; ``step``/``validate`` run one batch / the validation set."""

    def __init__(self, cfg: CGraspTrainConfig, train: GraspTensors, val: GraspTensors, hand: HandLayer,
                 annotations: dict) -> None:
        self.cfg = cfg
        self.train, self.val, self.hand = train, val, hand
        self.pair = tuple(int(i) for i in annotations["mano"]["palm_direction_vertices"])
        self.w_v = contact_weights(train)
        torch.manual_seed(cfg.seed)
        self.net = CGrasp()
        with torch.no_grad():
            self.net.dec_bn1.weight[:N_BPS] = cfg.bps_gain_init
        if cfg.init_from:
            load_cgrasp(cfg.init_from, module=self.net)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.ReduceLROnPlateau(self.opt, "min", patience=cfg.lr_patience, factor=0.5)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        # fixed validation samples: every val grasp under ``val_rotations`` of its object's cached rotations
        n, k = len(val), min(cfg.val_rotations, val.n_rotations)
        vg = torch.Generator().manual_seed(cfg.seed + 1)
        self.val_idx = torch.arange(n).repeat_interleave(k)
        self.val_k = torch.randint(0, val.n_rotations, (n * k,), generator=vg)
        self.val_z = torch.randn(n * k, self.net.latent_dim, generator=vg)

    def condition(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return batch["palm"] if self.cfg.direction else torch.zeros_like(batch["palm"])

    def losses(self, batch: dict[str, torch.Tensor], kl_scale: float = 1.0) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        lam = 1.0 - cfg.kl_coef
        out = self.net(batch["bps"], batch["field"], self.condition(batch))
        verts = self.hand(out["rotmats"], out["transl"])
        terms = grasp_losses(verts, batch, self.hand, self.w_v, contact_boost=cfg.contact_boost,
                             pen_weight=cfg.pen_weight, lam=lam)
        kl = _kl_per_dim(out["mean"], out["std"])
        terms["kl"] = kl_scale * cfg.kl_coef * kl.clamp_min(cfg.free_bits).sum()
        terms["features"] = lam * F.l1_loss(out["dist"].reshape(-1, 99, 3), batch["field"])
        if cfg.direction:
            terms["dir"] = cfg.dir_weight * lam * F.mse_loss(palm_direction(verts, self.pair), batch["palm"])
        terms["total"] = sum(terms.values())
        terms["kl_nats"] = kl.sum().detach()
        return terms

    def step(self, idx: torch.Tensor, kl_scale: float) -> dict[str, float]:
        self.net.train()
        k = torch.randint(0, self.train.n_rotations, (len(idx),), generator=self.gen)
        batch = self.train.batch(idx, k, self.hand.j0)
        terms = self.losses(batch, kl_scale)
        self.opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        self.opt.step()
        return {k: float(v.detach()) for k, v in terms.items()}

    @torch.no_grad()
    def validate(self, chunk: int = 128) -> dict[str, float]:
        """Validation losses (posterior path, eval mode) and, from the prior path (z ~ N(0, I), fixed), the direction
        error and how much the grasp changes with z (finger articulation spread, cm)."""
        self.net.eval()
        sums: dict[str, float] = {}
        errs, n = [], len(self.val_idx)
        for s in range(0, n, chunk):
            idx, k = self.val_idx[s:s + chunk], self.val_k[s:s + chunk]
            batch = self.val.batch(idx, k, self.hand.j0)
            terms = self.losses(batch)
            for name, v in terms.items():
                sums[name] = sums.get(name, 0.0) + float(v) * len(idx)
            out = self.net.decode(self.val_z[s:s + chunk], batch["bps"], self.condition(batch))
            verts = self.hand(out["rotmats"], out["transl"])
            errs.append(_angle_deg(palm_direction(verts, self.pair), batch["palm"]))
        res = {f"val_{k}": v / n for k, v in sums.items()}
        err = torch.cat(errs)
        res["val_dir_err_prior_mean_deg"] = float(err.mean())
        res["val_dir_err_prior_median_deg"] = float(err.median())
        res.update(self.latent_spread())
        return res

    @torch.no_grad()
    def latent_spread(self, n_cases: int = 16, n_z: int = 8) -> dict[str, float]:
        """For ``n_cases`` validation (object, direction) pairs, decode ``n_z`` prior samples: mean pairwise vertex
        distance (cm) of the hands with the root rotation and translation removed (finger pose only), and of the
        posed hands in the object frame."""
        self.net.eval()
        sel = torch.linspace(0, len(self.val_idx) - 1, n_cases).long()
        batch = self.val.batch(self.val_idx[sel], self.val_k[sel], self.hand.j0)
        rep = {k: v.repeat_interleave(n_z, 0) for k, v in batch.items()}
        z = torch.randn(n_cases * n_z, self.net.latent_dim, generator=torch.Generator().manual_seed(7))
        out = self.net.decode(z, rep["bps"], self.condition(rep))
        rot = out["rotmats"].clone()
        rot[:, 0] = torch.eye(3)
        fingers = self.hand(rot, torch.zeros_like(out["transl"])).reshape(n_cases, n_z, -1, 3)
        posed = self.hand(out["rotmats"], out["transl"]).reshape(n_cases, n_z, -1, 3)

        def spread(v: torch.Tensor) -> float:
            d = (v[:, :, None] - v[:, None]).norm(dim=-1).mean(-1)  # [cases, z, z]
            return float(d.sum((1, 2)).mean() / (n_z * (n_z - 1))) * 100

        return {"val_z_spread_fingers_cm": spread(fingers), "val_z_spread_posed_cm": spread(posed)}


def train_cgrasp(cfg: CGraspTrainConfig, out_path: str | Path, *, command: str = "",
                 train_split: str = "train", val_split: str = "val", show_progress: bool = True,
                 on_epoch: Callable[[dict, CGraspTrainer], None] | None = None) -> GraspNetTrainResult:
    """Train, early-stop on the validation loss, save the best weights (float16) and a model card beside them."""
    t0 = time.perf_counter()
    layer, annotations, train, val = grasp_training_data(cfg, train_split, val_split, show_progress)
    trainer = CGraspTrainer(cfg, train, val, layer, annotations)

    def kl_scale(epoch: int) -> float:
        return 1.0 if cfg.init_from else min(1.0, (epoch + 1) / max(cfg.kl_warmup_epochs, 1))

    run = run_epochs(
        trainer, cfg, out_path, len(train), t0, desc="cgrasp" if cfg.direction else "cgrasp-baseline",
        show_progress=show_progress, step=lambda idx, epoch: trainer.step(idx, kl_scale(epoch)),
        epoch_fields=lambda epoch: {"kl_scale": kl_scale(epoch)},
        postfix=lambda agg, val: dict(loss=f"{agg['total']:.4f}", val=f"{val['val_total']:.4f}",
                                      dir=f"{val['val_dir_err_prior_mean_deg']:.1f}", kl=f"{agg['kl_nats']:.1f}",
                                      zs=f"{val['val_z_spread_fingers_cm']:.2f}"),
        shown=lambda rec: {k: v for k, v in rec.items() if k in HISTORY_KEYS or k.startswith("train_")},
        on_epoch=on_epoch)
    out, sha, final_val = ship_best(trainer, run.best_state, out_path, load_cgrasp)
    wall = time.perf_counter() - t0
    card = cgrasp_card(cfg, out, sha, train, val, command, run.best_epoch, run.epochs_run, wall, final_val, run.history)
    card_path = out.with_suffix(".json")
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return GraspNetTrainResult(str(out), str(card_path), run.best_epoch, run.epochs_run, wall, final_val,
                               run.history)


def cgrasp_card(cfg: CGraspTrainConfig, path: Path, sha: str, train: GraspTensors, val: GraspTensors, command: str,
                best_epoch: int, epochs_run: int, wall_s: float, final_val: dict, history: list) -> dict:
    """The checkpoint's model card (DESIGN §4): what, data, command, seed, epochs, validation figures, licence."""
    what = ("CGrasp cVAE (released layout, 89 keys): right-hand MANO grasps for a BPS-encoded object and a requested "
            "palm direction" if cfg.direction else
            "Non-controllable CGrasp baseline (same layout, trained with a zero direction input and no direction "
            "loss, as GrabNet is)")
    return training_card(cfg, path, sha, train, val, command, best_epoch, epochs_run, wall_s, final_val, history,
                         HISTORY_KEYS, what=what,
                         storage="float16 state_dict (loads into float32 through service.core.nets.cgrasp.load_cgrasp)",
                         bps_basis="models/bps/basis.npz")


HISTORY_KEYS = ("epoch", "lr", "train_total", "val_total", "val_mesh_rec", "val_dist_h", "val_kl_nats",
                "val_dir_err_prior_mean_deg", "val_z_spread_fingers_cm", "val_z_spread_posed_cm", "elapsed_s")


def render_cgrasp_preview(cgrasp_path: str | Path, out_png: str | Path, *, refinenet_path: str | Path | None = None,
                          data_dir: str | Path = "datasets/grasps", split: str = "test", n_objects: int = 6,
                          n_samples: int = 2, seed: int = 0, size: int = 200) -> dict:
    """A grid PNG of generated grasps on the objects of ``split`` (held-out families in ``test``): per object, the
    palm direction of one of its synthesised grasps is requested and ``n_samples`` latents are decoded (then refined
    by RefineNet when given, 3 iterations as at inference); each tile shows two views. Returns per-tile figures."""
    from service.core.nets.bps import encode, load_basis, prepare_object_points
    from service.core.nets.refinenet import hand_to_object_distance
    from service.core.render import PALETTE, MeshItem, encode_png, render_views, tile_grid
    from service.training.synth.grasps import load_grasps
    from service.training.synth.grasps.dataset import object_mesh

    hand, ann = hand_and_annotations()
    layer = HandLayer(hand)
    pair = tuple(int(i) for i in ann["mano"]["palm_direction_vertices"])
    net, _ = load_cgrasp(cgrasp_path)
    rnet = None
    if refinenet_path is not None:
        from service.core.nets.refinenet import load_refinenet

        rnet, _ = load_refinenet(refinenet_path)
    g, manifest = load_grasps(data_dir, split)
    rng = np.random.default_rng(seed)
    objs = list(dict.fromkeys(int(i) for i in g["object_index"]))
    rng.shuffle(objs)
    fams, picks = set(), []
    for oi in objs:  # one object per family first
        if manifest["objects"][oi]["family"] not in fams:
            fams.add(manifest["objects"][oi]["family"])
            picks.append(oi)
    picks += [oi for oi in objs if oi not in picks]
    basis = load_basis()
    tiles, figures = [], []
    gen = torch.Generator().manual_seed(seed)
    for oi in picks[:n_objects]:
        entry = manifest["objects"][oi]
        mesh = object_mesh(manifest, oi)
        rows = np.nonzero(g["object_index"] == oi)[0]
        i = int(rng.choice(rows))
        r = g["object_rotation"][i].astype(np.float64)
        direction = torch.as_tensor(g["palm_direction"][i] @ r, dtype=torch.float32)  # canonical object frame
        prep = prepare_object_points(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        bps = torch.as_tensor(encode(prep.points, basis), dtype=torch.float32)[None].expand(n_samples, -1)
        cond = direction[None].expand(n_samples, -1).contiguous()
        out = net.sample(bps, cond, generator=gen)
        with torch.no_grad():
            verts = layer(out["rotmats"], out["transl"])
            if rnet is not None:
                pts = torch.as_tensor(prep.points, dtype=torch.float32)[None].expand(n_samples, -1, -1)
                ref = rnet(hand_to_object_distance(verts, pts), out["rotmats"][:, 1:], out["transl"],
                           out["rotmats"][:, 0], pts, hand_model=layer.from_axis_angle)
                verts = layer(ref["rotmats"], ref["transl"])
            err = _angle_deg(palm_direction(verts, pair), cond)
        u = -direction.numpy().astype(np.float64)
        side = np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.95 else np.cross(u, [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        views = [side + 0.35 * u, np.cross(u, side) + 0.35 * u]
        views = [tuple(w / np.linalg.norm(w)) for w in views]
        views = [(w[0], w[2], -w[1]) for w in views]  # render_views(up="z") takes y-up view vectors
        for s in range(n_samples):
            items = [MeshItem(np.asarray(mesh.vertices), np.asarray(mesh.faces), PALETTE["object"]),
                     MeshItem(verts[s].numpy().astype(np.float64), layer.faces.numpy(), PALETTE["hand"])]
            tiles.append(render_views(items, views=views, size=size, up="z"))
            figures.append({"object": entry["object_id"], "sample": s, "direction_error_deg": float(err[s])})
    cols = 2 * max(1, n_samples // 2) if n_samples > 1 else 3
    grid = tile_grid(tiles, cols)
    out_path = Path(out_png)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_bytes(encode_png(grid))
    return {"png": str(out_path), "tiles": figures}
