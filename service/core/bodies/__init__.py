"""The body-model layer: SMPL-X bodies and MANO hands (stand-in or official) through the ``smplx`` library."""
