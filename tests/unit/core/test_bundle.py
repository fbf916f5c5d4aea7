from pathlib import Path

from service.core.bundle import REPO_ROOT, public_path


def test_public_path_hides_the_server_layout(tmp_path):
    assert public_path(REPO_ROOT / "models" / "checkpoints" / "cgrasp.pt") == "models/checkpoints/cgrasp.pt"
    official = tmp_path / "official" / "cgrasp.pt"
    assert public_path(official, tmp_path / "official") == "$GRASP_MODEL_DIR/cgrasp.pt"
    assert public_path(Path("/somewhere/else/body.npz")) == "body.npz"
