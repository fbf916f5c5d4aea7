from pathlib import Path

from service.core.bundle import REPO_ROOT, public_path


def test_public_path_hides_the_server_layout(tmp_path):
    assert public_path(REPO_ROOT / "models" / "checkpoints" / "cgrasp.pt") == "models/checkpoints/cgrasp.pt"
    official = tmp_path / "official" / "cgrasp.pt"
    assert public_path(official, tmp_path / "official") == "$GRASP_MODEL_DIR/cgrasp.pt"
    assert public_path(Path("/somewhere/else/body.npz")) == "body.npz"


def test_a_service_bundle_drops_what_only_training_needs_and_samples_the_same():
    import torch

    from service.core.bundle import TRAINING_ONLY, ModelBundle

    full, lean = ModelBundle.load(device="cpu"), ModelBundle.load(device="cpu", inference_only=True)
    for name in ("cgrasp", "creach"):
        net = lean.network(name)
        assert all(getattr(net, m) is None for m in TRAINING_ONLY[name])
        size = lambda n: sum(p.numel() for p in n.parameters())  # noqa: E731
        assert size(net) < size(full.network(name))
    bps, direction = torch.randn(2, 4096), torch.nn.functional.normalize(torch.randn(2, 3), dim=1)
    z = torch.randn(2, 16)
    with torch.no_grad():
        a, b = full.network("cgrasp").decode(z, bps, direction), lean.network("cgrasp").decode(z, bps, direction)
    assert all(torch.equal(a[k], b[k]) for k in a)
