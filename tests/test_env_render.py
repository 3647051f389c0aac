"""Rendering: the original's drawing rules on the 65 x 65 canvas, and the antialiased resize."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbq.env import Layout, render_batch, wall_mask
from mbq.env.wall import _resize_matrix
from mbq.errors import InputError


def reference_canvas(p, lay=Layout()):
    """The drawing rules written out on the full grid (no window, no separability)."""
    c = np.arange(65.0)
    xx, yy = np.meshgrid(c, c, indexing="xy")
    g = np.exp(-((xx - p[0]) ** 2 + (yy - p[1]) ** 2) / (2 * 1.7**2))
    g = g / g.max()
    img = np.full((65, 65, 3), 255, np.uint8)
    m = wall_mask(lay.wall_x, lay.door_y)
    img[m] = 0
    img[~m, 1] = 255 - (255 * g[~m]).astype(np.uint8)
    img[~m, 2] = img[~m, 1]
    return img


STATES = [(10.0, 30.0), (28.7, 40.0), (31.2, 26.4), (59.7, 59.7), (4.3, 4.3), (45.5, 12.5), (33.0, 30.0)]


@pytest.mark.parametrize("p", STATES)
def test_canvas_follows_the_drawing_rules_exactly(p):
    np.testing.assert_array_equal(render_batch([p], 65)[0], reference_canvas(p))


def test_wall_and_border_pixels_are_black_and_the_rest_red_or_white():
    lay = Layout(40, 20)
    img = render_batch([(38.0, 18.0)], 65, lay.wall_x, lay.door_y)[0]  # the dot inside the door, near the wall
    m = wall_mask(lay.wall_x, lay.door_y)
    assert (img[m] == 0).all()
    assert (img[~m, 0] == 255).all() and (img[~m, 1] == img[~m, 2]).all()
    assert m[:, 4].all() and m[:, 60].all() and m[4].all() and m[60].all()  # border lines
    assert m[10, 37:44].all() and not m[10, 36] and not m[10, 44]  # wall columns W-3..W+3
    assert not m[16:25, 37:44].any() and m[15, 40] and m[25, 40]  # door rows D-4..D+4


@pytest.mark.parametrize("p", STATES)
@pytest.mark.parametrize("size", [65, 32, 64, 96])
def test_reddest_pixel_is_at_the_dot(p, size):
    img = render_batch([p], size)[0].astype(int)
    redness = img[..., 0] - img[..., 1]
    iy, ix = np.unravel_index(np.argmax(redness), redness.shape)
    scale = size / 65
    # the canvas pixel nearest the dot, mapped to the output grid (pixel centres at i + 0.5)
    assert abs((ix + 0.5) / scale - 0.5 - p[0]) <= 1.0 / scale + 0.5
    assert abs((iy + 0.5) / scale - 0.5 - p[1]) <= 1.0 / scale + 0.5


def test_resized_wall_stays_black_where_it_covers_the_whole_footprint():
    img = render_batch([(31.0, 30.0)], 32)[0]
    r = _resize_matrix(65, 32)
    m = wall_mask().astype(np.float32)
    cover = r @ m @ r.T  # share of each output pixel's weight that falls on wall pixels
    assert (img[cover > 1 - 1e-6] == 0).all()
    assert (img[cover < 1e-6, 0] == 255).all()


def test_resize_matches_torch_antialiased_bilinear():
    rng = np.random.default_rng(0)
    canvas = rng.uniform(0, 255, size=(3, 65, 65)).astype(np.float32)
    for size in (32, 16, 48, 96):
        r = _resize_matrix(65, size)
        ours = np.einsum("ij,njk,lk->nil", r, canvas, r)
        ref = torch.nn.functional.interpolate(
            torch.from_numpy(canvas)[None], size=(size, size), mode="bilinear", antialias=True, align_corners=False
        )[0].numpy()
        np.testing.assert_allclose(ours, ref, atol=2e-3)


def test_batch_with_per_state_layouts_equals_one_by_one():
    rng = np.random.default_rng(1)
    p = rng.uniform(6, 58, size=(9, 2))
    w = rng.integers(20, 45, size=9)
    d = rng.integers(10, 55, size=9)
    both = render_batch(p, 32, w, d, chunk=4)
    for i in range(9):
        np.testing.assert_array_equal(both[i], render_batch(p[i : i + 1], 32, int(w[i]), int(d[i]))[0])


def test_a_dot_off_the_canvas_still_renders():
    img = render_batch([(71.0, 30.0), (1000.0, -500.0)], 65)
    assert img.shape == (2, 65, 65, 3) and img[0, 30, 64, 1] == 0  # brightest at the nearest edge pixel


@pytest.mark.parametrize("size", [0, 4, 1000, 32.0, True])
def test_bad_img_size(size):
    with pytest.raises(InputError, match="img_size"):
        render_batch([(10.0, 10.0)], size)
