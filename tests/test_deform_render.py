import numpy as np
from PIL import Image

from acapkit import render
from acapkit.geometry import deformations as deform
from acapkit.geometry.template import get_template

T = get_template()


def test_bend_keeps_the_centre_line_length_and_twist_keeps_distances():
    line = np.zeros((101, 3))
    line[:, 1] = np.linspace(0.0, 2.0, 101)
    bent = deform.bend(line, 1.5, axis=1, toward=0)
    assert np.isclose(np.linalg.norm(np.diff(bent, axis=0), axis=1).sum(), 2.0, rtol=1e-4)
    # end tangent turned by the bend angle
    tangent = bent[-1] - bent[-2]
    assert np.isclose(np.arctan2(tangent[0], tangent[1]), 1.5, atol=0.02)
    bar = T.vertices * np.array([0.2, 2.0, 0.2])
    twisted = deform.twist(bar, 2.0)
    assert np.allclose(np.linalg.norm(twisted[:, [0, 2]], axis=1), np.linalg.norm(bar[:, [0, 2]], axis=1))
    assert np.allclose(twisted[:, 1], bar[:, 1])
    tapered = deform.taper(bar, 0.5)
    top = bar[:, 1] == bar[:, 1].max()
    assert np.isclose(np.abs(tapered[top][:, [0, 2]]).max(), 0.025)  # half of 0.05


def test_render_grid_writes_a_picture(tmp_path):
    path = tmp_path / "grid.png"
    cells = [
        dict(meshes=[(T.vertices, T.faces)], title="box"),
        dict(meshes=[(T.vertices * [0.2, 1, 0.2], T.faces), (T.vertices + 0.6, T.faces)], boxes=[np.zeros((8, 3))]),
        None,
    ]
    render.render_grid(str(path), cells, ncols=3, cell_size=128)
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape == (128, 384, 3)
    left, middle, right = image[:, :128], image[:, 128:256], image[:, 256:]
    assert (left != 255).any(axis=2).mean() > 0.2  # a shaded box fills the cell
    assert (middle != 255).any(axis=2).mean() > 0.05
    assert (right == 255).all()  # the empty cell stays blank
