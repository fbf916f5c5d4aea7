"""The rigged avatar of a finished whole-body job's sample (``avatar.glb``, and ``scene.glb?rigged=true``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from service import __version__
from service.core.bundle import ModelBundle
from service.usecases.wholebody import sample_meshes

if TYPE_CHECKING:
    from service.core.avatar.export import AvatarFile

SMPLX_KEYS = ("betas", "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
              "reye_pose", "expression", "transl")


def sample_avatar(bundle: ModelBundle, request: dict, sample: dict, *, influences: int = 8,
                  guide_hand: bool = False) -> AvatarFile:
    """The skinned, animated body of ``sample`` with the object and receptacle (and, with ``guide_hand``, the
    guiding hand) as static nodes."""
    from service.core.avatar.export import avatar_glb  # (torch: imported on first use, see service.runtime)

    parts = [(name, mesh) for name, mesh in sample_meshes(bundle, request, sample)
             if name != "body" and (guide_hand or name != "guide_hand")]
    smplx = sample["smplx"]
    body = bundle.bodies.get(smplx["body_model"])
    side = request.get("hand", "right")  # (the stored request's, validated at submission; "right" its default)
    return avatar_glb(body, {k: smplx[k] for k in SMPLX_KEYS if k in smplx}, side, sample["approach_direction"],
                      parts, num_influences=influences, generator=f"grasp-service {__version__}")


def report_headers(report: dict) -> dict[str, str]:
    """The avatar's skinning figures as response headers (they are in the file's ``asset.extras`` too)."""
    s = report["skinning"]
    return {"X-Skinning-Influences": str(s["influences"]),
            "X-Skinning-Vertices-Truncated": str(s["vertices_truncated"]),
            "X-Skinning-Error-Max-Mm": f"{s['grasp_error_mm']['max']:.4f}",
            "X-Skinning-Error-Mean-Mm": f"{s['grasp_error_mm']['mean']:.4f}",
            "X-Pose-Corrective-Targets": str(report["pose_correctives"]["morph_targets"])}
