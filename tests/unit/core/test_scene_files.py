import trimesh

from service.core.export import scene_png
from service.core.render import decode_png


def test_preview_close_ups_show_the_grasp_without_the_receptacle():
    obj = trimesh.creation.box((0.06, 0.06, 0.1))
    obj.apply_translation([0.0, 0.0, 0.85])
    hand = trimesh.creation.icosphere(radius=0.04)
    hand.apply_translation([0.0, -0.07, 0.85])
    shelf = trimesh.creation.box((0.22, 0.22, 0.24)).subdivide().subdivide()  # a case around the object and hand:
    shelf.apply_translation([0.0, 0.0, 0.85])
    # in a close-up it would hide them
    parts = [("receptacle", shelf), ("object", obj), ("body", hand)]
    img = decode_png(scene_png(parts, size=64, approach_direction=[0.0, -1.0, 0.0]))
    assert img.shape == (64, 64 * 5, 3)  # three scene views, two close-ups
    close = img[:, 64 * 3:].reshape(-1, 3).astype(int)
    blue = (close[:, 2] > close[:, 0] + 40).mean()  # the object's colour, not the receptacle's grey
    assert blue > 0.05
    no_close = decode_png(scene_png(parts, size=64, approach_direction=[0.0, -1.0, 0.0], close_up_m=None))
    assert no_close.shape == (64, 64 * 3, 3)
