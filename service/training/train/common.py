"""What CGrasp and RefineNet training share: the reconstruction losses, the hand and its annotations, the run's
result, shipping the best epoch, and the model card's common fields."""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch.nn import functional as F

from service.core.checksums import sha256_file
from service.core.nets.checkpoints import save_checkpoint
from service.training.synth.grasps.hand_kit import HAND_ASSET
from service.training.train.grasp_tensors import (
    GraspTensors,
    HandLayer,
    build_grasp_tensors,
    hand_object_distances,
)

if TYPE_CHECKING:
    from service.core.bodies.models import ManoHand
    from service.training.train.cgrasp import CGraspTrainConfig, CGraspTrainer
    from service.training.train.refinenet import RefineNetTrainConfig, RefineNetTrainer

    GraspNetConfig = CGraspTrainConfig | RefineNetTrainConfig
    GraspNetTrainer = CGraspTrainer | RefineNetTrainer

LICENCE = "Apache-2.0 (weights trained by this project on its own synthetic grasps; no GRAB data)"


def grasp_losses(pred_verts: torch.Tensor, batch: dict[str, torch.Tensor], hand: HandLayer,
                 w_v: torch.Tensor, *, contact_boost: float, pen_weight: float, lam: float) -> dict[str, torch.Tensor]:
    """The reconstruction terms shared by CGrasp and RefineNet: vertices, edges, h2o, signed o2h, penetration."""
    gt = batch["verts"]
    e = hand.edges
    edge_pred = pred_verts[:, e[:, 0]] - pred_verts[:, e[:, 1]]
    edge_gt = gt[:, e[:, 0]] - gt[:, e[:, 1]]
    dist = hand_object_distances(pred_verts, batch["points"], batch["point_normals"], hand.vertex_normals(pred_verts))
    w_h = w_v.pow(0.4) + contact_boost * (batch["h2o"] < 0.005).float()
    o2h_gt = batch["o2h"]
    w_o = torch.ones_like(o2h_gt)
    w_o = torch.where((o2h_gt < -0.005) | (o2h_gt > 0.01), torch.full_like(w_o, 0.1), w_o)
    w_o = torch.where(dist.o2h < 0, torch.full_like(w_o, 1.5), w_o)
    near = (dist.h2o < 0.02).float()
    return {
        "mesh_rec": 35 * lam * ((gt - pred_verts).abs() * w_v[None, :, None]).mean(),
        "edge": 30 * lam * F.l1_loss(edge_pred, edge_gt),
        "dist_h": 35 * lam * ((dist.h2o - batch["h2o"]).abs() * w_h).mean(),
        "dist_o": 30 * lam * ((dist.o2h - o2h_gt).abs() * w_o).mean(),
        "pen": pen_weight * lam * (F.relu(-dist.h2o_signed) * near).mean(),
    }


def hand_and_annotations() -> tuple[ManoHand, dict]:
    """The stand-in right MANO hand and its annotations."""
    from service.core.bodies.registry import BodyModels

    bm = BodyModels()
    return bm.get(HAND_ASSET), bm.annotations(HAND_ASSET)


@dataclass
class GraspNetTrainResult:
    """What a CGrasp or RefineNet run did: its history, the best epoch's validation figures, where the files went."""

    checkpoint: str
    card: str
    best_epoch: int
    epochs_run: int
    wall_s: float
    best_val: dict
    history: list = field(default_factory=list)


def round_floats(d: dict, nd: int = 5) -> dict:
    """``d`` with its float values rounded to ``nd`` digits (for logs and model cards)."""
    return {k: (round(v, nd) if isinstance(v, float) else v) for k, v in d.items()}


def ship_best(trainer: GraspNetTrainer, best_state: dict, out_path: str | Path, loader: Callable
              ) -> tuple[Path, str, dict]:
    """Save the best epoch's weights (float16) and validate the file as shipped, reloaded into float32 by
    ``loader``; returns (path, sha256, validation figures)."""
    trainer.net.load_state_dict(best_state)
    out = Path(out_path)
    sha = save_checkpoint(trainer.net, out)
    trainer.net, _ = loader(out)
    return out, sha, trainer.validate()


def training_card(cfg: GraspNetConfig, path: Path, sha: str, train: GraspTensors, val: GraspTensors, command: str,
                  best_epoch: int, epochs_run: int, wall_s: float, final_val: dict, history: list,
                  history_keys: tuple[str, ...], **head: Any) -> dict:
    """The fields every grasp-network model card shares (DESIGN §4): data, command, seed, config, epochs, wall time,
    validation figures of the reloaded file, history, licence; ``head`` (name, what, storage, ...) goes first."""
    return {
        "name": path.stem, **head, "file": path.name, "sha256": sha, "bytes": path.stat().st_size,
        "hand_asset": HAND_ASSET,
        "data": {"dir": cfg.data_dir, "train": {"grasps": len(train), "objects": len(train.object_ids),
                                                "manifest_sha256": train.manifest_sha256},
                 "val": {"dir": cfg.val_data_dir or cfg.data_dir, "grasps": len(val), "objects": len(val.object_ids),
                         "manifest_sha256": val.manifest_sha256}},
        "command": command, "seed": cfg.seed, "config": asdict(cfg),
        "initialised_from": None if not cfg.init_from else {"path": cfg.init_from, "sha256": file_sha(cfg.init_from)},
        "epochs_run": epochs_run, "best_epoch": best_epoch, "wall_time_s": round(wall_s, 1),
        "threads": torch.get_num_threads(),
        "validation_at_best_epoch_reloaded": round_floats(final_val),
        "history_every_10_epochs": [round_floats({k: v for k, v in h.items() if k in history_keys})
                                    for h in history if h["epoch"] % 10 == 0 or h["epoch"] == best_epoch],
        "licence": LICENCE,
        "eval": None,
        "eval_note": "filled in from `grasp-service eval cgrasp` (held-out families) when measured",
    }


def file_sha(path: str | Path) -> str:
    """sha256 of a file."""
    return sha256_file(Path(path))


def grasp_training_data(cfg: GraspNetConfig, train_split: str, val_split: str, show_progress: bool
                        ) -> tuple[HandLayer, dict, GraspTensors, GraspTensors]:
    """The hand layer, its annotations and the train / validation tensors of ``cfg.data_dir`` (the validation split
    from ``cfg.val_data_dir`` when set: a set made in shards has no split of its own; rotation-augmented as ``cfg``
    says; cached)."""
    from tqdm import tqdm

    hand, annotations = hand_and_annotations()
    layer = HandLayer(hand)
    kw = dict(n_rotations=cfg.n_rotations, rotation_mode=cfg.rotation_mode, seed=cfg.seed)
    with tqdm(desc="BPS under rotations", unit="object", disable=not show_progress) as bar:
        train = build_grasp_tensors(cfg.data_dir, train_split, layer, annotations, progress=bar.update, **kw)
        val = build_grasp_tensors(cfg.val_data_dir or cfg.data_dir, val_split, layer, annotations,
                                  progress=bar.update, **kw)
    return layer, annotations, train, val


@dataclass
class EpochRun:
    """What :func:`run_epochs` leaves: the best epoch's weights, the epochs run and one history row per epoch."""

    best_epoch: int
    epochs_run: int
    best_state: dict | None
    history: list[dict]


def run_epochs(trainer: GraspNetTrainer, cfg: GraspNetConfig, out_path: str | Path, n_train: int, t0: float, *,
               desc: str, show_progress: bool, step: Callable[[torch.Tensor, int], dict[str, float]],
               postfix: Callable[[dict[str, float], dict[str, float]], dict[str, str]],
               shown: Callable[[dict], dict], epoch_fields: Callable[[int], dict] | None = None,
               on_epoch: Callable[[dict, GraspNetTrainer], None] | None = None) -> EpochRun:
    """The epochs of a grasp-network run: shuffled batches through ``step(indices, epoch)``, validation, the
    plateau scheduler, the best weights kept (and written to ``out_path`` as they improve), early stopping after
    ``cfg.patience`` epochs without improvement or past ``cfg.time_limit_min``."""
    from tqdm import tqdm

    steps = max(1, n_train // cfg.batch_size)
    best, best_epoch, best_state, bad = float("inf"), -1, None, 0
    history: list[dict] = []
    bar = tqdm(range(cfg.epochs), desc=desc, unit="epoch", disable=not show_progress)
    epoch = -1
    for epoch in bar:
        perm = torch.randperm(n_train, generator=trainer.gen)
        agg: dict[str, float] = {}
        for s in range(steps):
            terms = step(perm[s * cfg.batch_size:(s + 1) * cfg.batch_size], epoch)
            for key, v in terms.items():
                agg[key] = agg.get(key, 0.0) + v / steps
        val_res = trainer.validate()
        score = val_res["val_total"]
        trainer.sched.step(score)
        rec = {"epoch": epoch, "lr": trainer.opt.param_groups[0]["lr"],
               **(epoch_fields(epoch) if epoch_fields is not None else {}),
               **{f"train_{k}": v for k, v in agg.items()}, **val_res, "elapsed_s": time.perf_counter() - t0}
        history.append(rec)
        if score < best:  # best so far: the file stays current, so others can integrate against it
            best, best_epoch, bad = score, epoch, 0
            best_state = copy.deepcopy(trainer.net.state_dict())
            save_checkpoint(trainer.net, out_path)
        else:
            bad += 1
        bar.set_postfix(**postfix(agg, val_res))
        if show_progress:
            tqdm.write(json.dumps(round_floats(shown(rec), 4)))
        if on_epoch is not None:
            on_epoch(rec, trainer)
        if bad >= cfg.patience:
            break
        if cfg.time_limit_min is not None and time.perf_counter() - t0 > cfg.time_limit_min * 60:
            break
    bar.close()
    return EpochRun(best_epoch, epoch + 1, best_state, history)
