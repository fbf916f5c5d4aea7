"""Standing places a body of a given size can use: its size from betas or a height, the reach envelope of balanced
bodies (``models/standing/reach_envelope.npz``), the receptacle's occupancy around an object, and the ReachingField
stage that drops and weights directions by them."""
