"""Reaching-pose synthesiser: SMPL-X bodies whose right wrist is on a target with a requested arm direction.

Training data for CReach (issue 5), made with the shipped stand-in body instead of GRAB/CIRCLE captures. Every
record is in CReach's canonical training frame (research notes §1.3, §2.3): y-up, floor at y = 0 (the lowest vertex
of the body), the body facing +z (the horizontal projection of the root's local z axis is +z), and the reaching
wrist at x = z = 0, so the wrist target is (0, h, 0).

How a batch is made (all batched torch on the CPU; :mod:`.synthesis`):

1. **Targets** (:mod:`.starts`): per target, gender, betas ~ N(0, I) clipped, a wrist height h in [0.05, 2.0] m and
   an arm direction d (wrist -> elbow unit vector) whose elevation lies in a height-dependent reachable band
   (:func:`elevation_band`: the elbow is above the wrist for floor targets and below it for overhead ones) and
   whose azimuth is mostly straight back towards the body (the whole-body stage always asks for that) with some
   lateral spread.
2. **Starts** (:mod:`.starts`): several starting poses per target from a style library (stand, stretch, tiptoe,
   stoop, squat, kneel on one knee, kneel on both, lunge), drawn with height-band weights and randomised; each
   start also draws a rest style for the other arm (hanging, hand on the hip, forward, out for balance, on the
   thigh) and relaxed finger curls. The start doubles as the style's pose prior.
3. **Inverse kinematics** (:mod:`.solver` on :mod:`.body`): Adam on global orient, translation and the 21 body
   joints of a differentiable forward kinematics + linear-blend skinning of a vertex subset (soles, knees, the
   simplified body, gaze pair; :mod:`.kit`), exact for the stand-in (its pose correctives are zero; finger poses
   are folded into the wrist frames), with the centre of mass from lumped vertex masses of the mesh's own volume.
4. **Verification** (:mod:`.checks`) with the ``smplx`` library on the full mesh (:mod:`.posing`), after the exact
   canonicalisation (:mod:`.records`: yaw about the wrist, wrist to x = z = 0, lowest vertex to y = 0): wrist
   error <= 1 cm, arm direction error <= 3 deg, centre of mass (volume centroid of the closed posed mesh) inside
   the convex hull of the floor contacts (:mod:`.balance`), joint limits (:mod:`.limits`), gaze angle, arm-torso
   clearance (:mod:`.capsules`). Failures are rejected; the best few passing starts per target are kept,
   preferring distinct styles.
5. **Mirroring** (research notes §2.5; :mod:`.records`): each kept right reach gets its exact mirror as a left
   reach (M·R·M on every joint rotation, left/right slots swapped, transl.x negated), so the two sides balance
   exactly.

Records (:data:`RECORD_FIELDS`) hold the CReach conditions in the notes' order (``condition`` = wrist height 1,
arm direction 3, betas 10, grasp type 1) and what training needs to pose the body (full pose, transl, betas,
gender). :mod:`.dataset` writes and reads the sharded splits, :mod:`.preview` draws a sheet of them.
"""

from service.training.synth.reaches.balance import support_margin, trunk_lean_deg, volume_centroid
from service.training.synth.reaches.config import (
    ARM_STYLES,
    GENDERS,
    HEIGHT_BANDS,
    HEIGHT_RANGE,
    NUM_BODY,
    STYLES,
    ReachSynthConfig,
    height_band,
)
from service.training.synth.reaches.dataset import SPLITS, generate, load_split, split_of
from service.training.synth.reaches.kit import BodyKit, body_kit
from service.training.synth.reaches.limits import joint_limits
from service.training.synth.reaches.posing import pose_smplx, smplx_model
from service.training.synth.reaches.preview import render_preview
from service.training.synth.reaches.records import RECORD_FIELDS, canonicalise, make_condition, mirror_records
from service.training.synth.reaches.solver import Solver
from service.training.synth.reaches.starts import Batch, elevation_band, sample_batch, sample_directions
from service.training.synth.reaches.synthesis import synthesise_batch

__all__ = [
    "ARM_STYLES", "GENDERS", "HEIGHT_BANDS", "HEIGHT_RANGE", "NUM_BODY", "RECORD_FIELDS", "SPLITS", "STYLES", "Batch",
    "BodyKit", "ReachSynthConfig", "Solver", "body_kit", "canonicalise", "elevation_band", "generate", "height_band",
    "joint_limits", "load_split", "make_condition", "mirror_records", "pose_smplx", "render_preview", "sample_batch",
    "sample_directions", "smplx_model", "split_of", "support_margin", "synthesise_batch", "trunk_lean_deg",
    "volume_centroid",
]
