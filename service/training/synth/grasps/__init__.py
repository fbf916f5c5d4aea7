"""Optimisation-based synthesis of right-hand MANO grasps on procedural objects (training data for CGrasp).

Recipe (DESIGN §10), batched in torch on the CPU, one object at a time (:mod:`.synthesizer`):

1. **Pre-shape and placement.** Each candidate starts from one of four canonical hand shapes (power wrap,
   precision pinch, tripod, lateral; :mod:`.shapes`), jittered. A random surface point and its normal tilted by
   about 20° give the approach direction ``u`` (unit, from the object towards the hand: the API's sense); a ray
   along −u from outside gives the target point. The hand is turned so that its palm direction (annotated vertex
   pair) is −u, with a roll about u chosen so that the object's span between thumb and fingers fits the shape's
   aperture (candidates where no roll fits are dropped), and slid along u until its palm or knuckles first touch
   the object (GraspIt's approach); pinch shapes stop with their fingertips around the part to hold.
2. **Closing.** Every finger joint closes in small steps towards the shape's closed pose; a link that touches the
   object stops, with the joints proximal to it (GraspIt's auto-grasp), the distal ones go on.
3. **Refinement.** Adam on global orientation, translation and the finger parameters: contact attraction of each
   active finger's inner (palmar) surface and of the palm's, weaker attraction of all inner vertices near the
   surface, a penetration penalty from the object's signed distance, thumb opposition (the thumb's contact normal
   against the fingers'), finger–finger collision spheres, and a prior towards the pre-shape. Joint limits are hard:
   the finger parameters live in a box (:mod:`.fingers`) and are projected back after each step. Then the
   fingers close once more from there (links that touch stay), and a short relaxation opens any link, or backs
   off a palm, that still sinks in by more than 0.7 mm (by the grid).
4. **Acceptance**, re-checked on the exact signed distance (:class:`service.core.geometry.sdf.MeshSDF`, on the vertices
   and the face centroids): max penetration ≤ 2 mm, the thumb and at least two other fingers in contact
   (a vertex of the finger within 1 mm of the surface, DESIGN §7's contact threshold), and force closure
   (friction 0.5, :mod:`.force_closure`) on one contact per touching link.

Speed: the hands are posed by the core's lean MANO forward (:class:`service.core.bodies.lean_mano.SkinnedHand`, with
its joints); the signed distance used during optimisation is a grid around the object, sampled trilinearly
(:mod:`.object_fields`), built by the core's compiled distance grid with exact values at the nodes next to the
surface; the exact distance is evaluated only on finished candidates, where the grid puts a point within a few
millimetres of the surface.

Finger pose: 20 parameters (per long finger: MCP flexion and spread, PIP and DIP flexion; thumb: CMC flexion and
opposition, MCP and IP flexion) mapped linearly to the 45 MANO axis-angle numbers, with axes computed from the hand
model's own rest joints, so the same code serves the stand-in and the licensed MANO.

Frames: objects are the procedural meshes (bbox centre at the origin, z-up); each accepted grasp is then turned with its
object by a random rotation about z (objects stay upright) and the record holds that pose (world = R·v + t). Hands are
right hands; :func:`~.frames.mirror_grasp` gives the left-hand parameters of the mirrored scene (DESIGN §3), which pose
MANO_LEFT into the mirrored mesh.

The hand and what is derived from it once: :mod:`.hand_kit`; settings and criteria: :mod:`.config`; records and
shards: :mod:`.records`, :mod:`.dataset`; a preview sheet: :mod:`.preview`.
"""

from service.training.synth.grasps.config import CONTACT_M, MAX_PENETRATION_M, GraspSynthConfig
from service.training.synth.grasps.dataset import load_grasps, select_objects, synthesize_dataset
from service.training.synth.grasps.fingers import FINGER_JOINTS, FINGERS, LONG_FINGERS, N_PARAMS, FingerModel
from service.training.synth.grasps.force_closure import FC_MIN_EPSILON, FRICTION, force_closure
from service.training.synth.grasps.frames import mirror_grasp, transform_mano
from service.training.synth.grasps.hand_kit import HAND_ASSET, HandKit
from service.training.synth.grasps.object_fields import MeshNormals, SDFGrid, SurfaceSamples
from service.training.synth.grasps.preview import render_preview
from service.training.synth.grasps.records import SHARD_ARRAYS, GraspRecord, ObjectResult
from service.training.synth.grasps.shapes import APERTURE, SHAPE_NAMES, SHAPES, CanonicalShape
from service.training.synth.grasps.synthesizer import GraspSynthesizer

__all__ = [
    "APERTURE", "CONTACT_M", "FC_MIN_EPSILON", "FINGERS", "FINGER_JOINTS", "FRICTION", "HAND_ASSET", "LONG_FINGERS",
    "MAX_PENETRATION_M", "N_PARAMS", "SHAPES", "SHAPE_NAMES", "SHARD_ARRAYS", "CanonicalShape", "FingerModel",
    "GraspRecord", "GraspSynthConfig", "GraspSynthesizer", "HandKit", "MeshNormals", "ObjectResult", "SDFGrid",
    "SurfaceSamples", "force_closure", "load_grasps", "mirror_grasp", "render_preview", "select_objects",
    "synthesize_dataset", "transform_mano",
]
