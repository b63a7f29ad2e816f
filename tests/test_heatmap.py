"""Per-vertex values rendered on the mesh (ghum_dr.scenes.heatmap)."""
import numpy as np
import pytest
from PIL import Image

from ghum_dr.scenes.heatmap import OUTSIDE_GREY, default_vmax, render_views, save_heatmap_png, value_colours


def test_value_colours_clip_saturate_and_grey_out():
    values = np.array([0.0, 1.0, 2.0, 50.0, 1.0])
    mask = np.array([True, True, True, True, False])
    colours = value_colours(values, vmin=0.0, vmax=2.0, mask=mask)
    assert colours.shape == (5, 3) and (colours >= 0).all() and (colours <= 1).all()
    np.testing.assert_allclose(colours[3], colours[2])             # above vmax: saturated
    np.testing.assert_allclose(colours[4], OUTSIDE_GREY)            # outside the mask: grey
    luminance = colours[:3] @ [0.2126, 0.7152, 0.0722]
    assert (np.diff(luminance) > 0).all()                          # inferno brightens with the value
    assert default_vmax(np.r_[np.ones(95), np.full(5, 100.0)]) == pytest.approx(1.0)


def _body_pixels(image):
    return image[image.min(-1) < 250].astype(float)


def test_front_and_back_views_show_only_their_side(ghuml_artist):
    """Values that are high on the front (+z) half: the front view is bright, the back view
    dark. The surface hides the other half, as a scatter of vertices would not."""
    v = np.asarray(ghuml_artist.rest_vertices, np.float64)
    values = (v[:, 2] > np.median(v[:, 2])).astype(float)
    front, back = render_views(v, ghuml_artist.faces, value_colours(values, vmax=1.0), height=96)
    assert front.shape == (96, 64, 3)
    f, b = _body_pixels(front), _body_pixels(back)
    assert len(f) > 300 and len(b) > 300                            # the body fills the frame
    assert f[:, 0].mean() > 1.5 * b[:, 0].mean()


def test_save_heatmap_png_panels_and_mask(ghuml_artist, tmp_path):
    v = np.asarray(ghuml_artist.rest_vertices, np.float64)
    hand = ghuml_artist.hand_l_mask
    path = save_heatmap_png(tmp_path / "h.png", v, ghuml_artist.faces, {"a": v[:, 1], "b": -v[:, 1]},
                            "height (m)", mask=hand, views=("front",), height=96)
    image = np.asarray(Image.open(path))
    assert image.ndim == 3 and image.shape[1] > image.shape[0]       # two panels and a colour bar
    with pytest.raises(ValueError, match="view must be one of"):
        save_heatmap_png(tmp_path / "x.png", v, ghuml_artist.faces, {"a": v[:, 1]}, "m", views=("side",))
    assert not (tmp_path / "x.png").exists()
