"""Where the repository's shipped files live (models, datasets), resolved from the package's own location."""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
MODELS_DIR = REPO_ROOT / "models"
CHECKPOINT_DIR = MODELS_DIR / "checkpoints"
STANDIN_DIR = MODELS_DIR / "bodies" / "standin"
BPS_BASIS_PATH = MODELS_DIR / "bps" / "basis.npz"
REACH_ENVELOPE_PATH = MODELS_DIR / "standing" / "reach_envelope.npz"
DATASETS_DIR = REPO_ROOT / "datasets"
GRASPS_DIR = DATASETS_DIR / "grasps"
REACHES_DIR = DATASETS_DIR / "reaches"
