"""The rigged avatar of a whole-body grasp for game engines: a skinned SMPL-X body in glTF with its reach clip.

``rig`` (skeleton, weights, correctives, reference skinning), ``reach_clip`` (the animation's keyframes),
``correctives`` (pose correctives as morph targets), ``gltf`` (the GLB writer), ``export`` (one call for a sample).
"""
