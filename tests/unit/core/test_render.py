"""The headless renderer: PNG encoding, framing, z-buffer order, views, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.core.render import PALETTE, MeshItem, decode_png, encode_png, render_png, render_views, scene_items

WHITE = np.array([255, 255, 255])


def test_png_round_trip():
    img = (np.random.default_rng(0).random((7, 5, 3)) * 255).astype(np.uint8)
    data = encode_png(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert np.array_equal(decode_png(data), img)


def test_box_is_framed_and_shaded():
    box = trimesh.creation.box((1.0, 2.0, 0.5))
    img = render_views([box], views=("front",), size=64)
    assert img.shape == (64, 64, 3)
    assert np.all(img[0, 0] == WHITE) and np.all(img[-1, -1] == WHITE)  # corners are background
    centre = img[32, 32].astype(int)
    assert np.all(centre < 250)  # the box covers the centre
    # the box is taller than wide in a y-up front view
    covered = np.any(img != WHITE, axis=2)
    rows = np.nonzero(covered.any(1))[0]
    cols = np.nonzero(covered.any(0))[0]
    assert (rows.max() - rows.min()) > 1.7 * (cols.max() - cols.min())


def test_nearest_surface_wins():
    far = trimesh.creation.box((1.0, 1.0, 0.1))
    far.apply_translation((0, 0, -1.0))
    near = trimesh.creation.box((0.3, 0.3, 0.1))
    red, blue = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    for order in ((far, blue, near, red), (near, red, far, blue)):  # the draw order must not matter
        items = [MeshItem(order[0].vertices, order[0].faces, order[1]),
                 MeshItem(order[2].vertices, order[2].faces, order[3])]
        img = render_views(items, views=("front",), size=80).astype(int)
        c = img[40, 40]
        assert c[0] > 3 * max(c[2], 1), "the near (red) box must hide the far (blue) one"
        edge = img[40, 28]  # outside the small box, inside the large one
        assert edge[2] > 3 * max(edge[0], 1)
        # from behind, the large box hides the small one
        back = render_views(items, views=("back",), size=80).astype(int)[40, 40]
        assert back[2] > 3 * max(back[0], 1)


def test_views_differ_and_z_up_frame():
    # a flat plate lying in the x-y plane (z-up world: a table top) is a line seen from the front in z-up,
    # a full square from the top
    plate = trimesh.creation.box((1.0, 1.0, 0.02))
    front, top = (render_views([plate], views=(v,), size=64, up="z") for v in ("front", "top"))
    cover = [np.count_nonzero(np.any(i != WHITE, axis=2)) for i in (front, top)]
    assert cover[1] > 10 * cover[0]
    multi = render_views([plate], views=("front", "top", "left"), size=32, up="z")
    assert multi.shape == (32, 96, 3)


def test_deterministic_and_writes(tmp_path):
    sphere = trimesh.creation.icosphere(3)
    a = render_png([sphere], tmp_path / "a.png", size=48)
    b = render_png([sphere], size=48)
    assert a == b
    assert (tmp_path / "a.png").read_bytes() == a


def test_bad_input():
    with pytest.raises(ValueError):
        render_views([], size=16)
    with pytest.raises(ValueError):
        render_views([(np.zeros((3, 3)), np.array([[0, 1, 5]]))], size=16)
    with pytest.raises(ValueError):
        render_views([trimesh.creation.box()], up="x", size=16)


def test_scene_items_colours():
    table = trimesh.creation.box((1.0, 1.0, 0.05))
    cup = trimesh.creation.cylinder(0.04, 0.1)
    cup.apply_translation((0, 0, 0.1))
    items = scene_items(object=cup, receptacle=table, hands=[(cup.vertices + 0.1, cup.faces)])
    assert [it.color for it in items] == [PALETTE["receptacle"], PALETTE["object"], PALETTE["hand"]]
    img = render_views(items, views=("top",), size=64, up="z")
    assert img.shape == (64, 64, 3)


def test_rasterise_finds_the_nearest_covering_triangle_at_every_pixel_centre():
    """Against a brute-force oracle: every pixel centre tested against every triangle (pixels within a hair of an
    edge, where either answer is right, are left out)."""
    from service.core.raster import rasterise

    rng = np.random.default_rng(3)
    w, h, n = 40, 30, 60
    p = np.concatenate([rng.uniform(-8, 48, (3 * n, 2)), np.repeat(rng.permutation(n)[:, None] * 0.1, 3, 0)], 1)
    f = np.arange(3 * n).reshape(n, 3)  # flat triangles, each at its own depth
    face, bary = rasterise(p, f, w, h)
    qx, qy = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    q = np.stack([qx.ravel(), qy.ravel()], 1)
    a, b, c = p[f[:, 0], :2], p[f[:, 1], :2], p[f[:, 2], :2]

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    area = cross(b - a, c - a)
    w0 = cross(b[None] - q[:, None], c[None] - q[:, None]) / area
    w1 = cross(c[None] - q[:, None], a[None] - q[:, None]) / area
    bc = np.stack([w0, w1, 1 - w0 - w1], -1)  # [pixels, triangles, 3]
    covered = (bc >= 0).all(-1)
    depth = np.where(covered, p[f[:, 0], 2][None], -np.inf)
    expected = np.where(covered.any(1), depth.argmax(1), -1)
    clear = (np.abs(bc) > 1e-6).all(-1).all(1)  # no edge through the pixel centre
    assert clear.mean() > 0.9 and (expected[clear] >= 0).mean() > 0.5
    assert np.array_equal(face[clear], expected[clear])
    hit = clear & (expected >= 0)
    np.testing.assert_allclose(bary[hit], bc[hit, expected[hit]], atol=1e-9)
