"""The whole-body stage: guiding hand and CReach body → optimisation → exact metrics (start at ``pipeline``)."""

from service.core.wholebody.pipeline import scene_meshes, synthesize_wholebody
from service.core.wholebody.profiles import PROFILES, Profile, get_profile

__all__ = ["PROFILES", "Profile", "get_profile", "scene_meshes", "synthesize_wholebody"]
