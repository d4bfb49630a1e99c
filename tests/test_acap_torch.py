import numpy as np
import pytest

torch = pytest.importorskip("torch")

from acapkit.geometry import acap  # noqa: E402
from acapkit.geometry import deformations as deform
from acapkit.geometry.template import box_mesh, get_template  # noqa: E402
from dsgnet.nn.acap_decode import ACAPDecoder, deformation_from_features  # noqa: E402

T = get_template()


def sample_features():
    bar = T.vertices * np.array([0.3, 2.0, 0.3])
    shapes = [deform.bend(bar, 1.0, toward=0), deform.twist(bar, 4.0), deform.taper(bar, 0.4) * 1.5]
    return np.stack([acap.encode(s, T, encoding="reference") for s in shapes])


def test_matches_numpy_decode():
    f = sample_features()
    centers = np.array([[0.0, 0, 0], [1, 2, 3], [-1, 0, 1]])
    expected = acap.decode(f, center=centers)
    decoder = ACAPDecoder()
    got64 = decoder(torch.tensor(f), torch.tensor(centers)).numpy()
    assert np.abs(got64 - expected).max() < 1e-10
    got32 = decoder(torch.tensor(f, dtype=torch.float32), torch.tensor(centers, dtype=torch.float32))
    assert got32.dtype == torch.float32
    assert np.abs(got32.numpy() - expected).max() < 1e-5
    # no centre: the reference's vertex mean, as numpy
    assert np.abs(decoder(torch.tensor(f)).numpy() - acap.decode(f)).max() < 1e-10


def test_gradient_flows_to_features():
    f = torch.tensor(sample_features()[:1], dtype=torch.float32, requires_grad=True)
    target = torch.tensor(acap.decode(f.detach().numpy() * 1.01), dtype=torch.float32)
    loss = ((ACAPDecoder()(f) - target) ** 2).sum()
    loss.backward()
    assert torch.isfinite(f.grad).all() and f.grad.abs().max() > 0


@pytest.mark.parametrize("backend", ["sparse", "dense"])
def test_gradcheck_small_mesh(backend, rng):
    v, faces = box_mesh(segments=2)
    decoder = ACAPDecoder(reference=(v, faces), backend=backend)
    deformed = v * np.array([1.0, 1.5, 0.7]) + rng.normal(scale=0.01, size=v.shape)
    f = acap.encode(deformed, (v, faces), encoding="reference")
    x = torch.tensor(f[None], requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: decoder(y), (x,), eps=1e-6, atol=1e-6)
    assert np.abs(decoder(x).detach().numpy()[0] - acap.decode(f, reference=(v, faces))).max() < 1e-10


def test_gradients_from_features_match_numpy_including_zero_rotation():
    f = sample_features()[1]
    f[:10, :3] = 0.0  # exact zero rotation: the small-angle branch
    t = torch.tensor(f, requires_grad=True)
    got = deformation_from_features(t)
    assert np.abs(got.detach().numpy() - acap.deformation_from_features(f)).max() < 1e-12
    got.sum().backward()
    assert torch.isfinite(t.grad).all()


def test_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="features must be"):
        ACAPDecoder()(torch.zeros(2, 10, 9))


def test_large_batches_are_decoded_in_chunks_with_the_same_result():
    f = np.concatenate([sample_features()] * 4)  # 12 parts, chunks of 5
    centers = np.arange(36.0).reshape(12, 3)
    got = ACAPDecoder(chunk=5)(torch.tensor(f), torch.tensor(centers)).numpy()
    assert np.abs(got - acap.decode(f, center=centers)).max() < 1e-10
    x = torch.tensor(f, requires_grad=True)
    ACAPDecoder(chunk=5)(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_no_grad_decode_through_numpy_equals_the_differentiable_one():
    f = sample_features()
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        x = torch.tensor(f, dtype=dtype)
        with torch.no_grad():
            fast = ACAPDecoder()(x)  # acapkit's numpy decode
        graph = ACAPDecoder()(x.clone().requires_grad_(True))  # T by torch ops
        assert fast.dtype == dtype and graph.requires_grad
        assert (fast - graph.detach()).abs().max().item() < tol


def test_no_grad_decode_lets_nan_through_and_a_centre_with_a_gradient_keeps_the_graph():
    f = torch.tensor(sample_features())
    f[1, 7, 4] = float("nan")
    with torch.no_grad():
        v = ACAPDecoder()(f)  # a diverged network's output: NaN vertices, as the graph path gives
    assert torch.isnan(v[1]).any() and torch.isfinite(v[[0, 2]]).all()
    centers = torch.zeros(3, 3, requires_grad=True)
    out = ACAPDecoder()(f[[0, 2]], centers[:2])
    assert out.requires_grad
    out.sum().backward()
    assert torch.isfinite(centers.grad[:2]).all() and centers.grad[:2].abs().max() > 0
