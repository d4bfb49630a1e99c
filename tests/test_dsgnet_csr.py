"""dsgnet.nn.sparse_matmul: the compiled sparse product against scipy's, and the bfloat16 wide layers."""

import contextlib

import numpy as np
import pytest
import torch
from scipy import sparse

from dsgnet.nn import MeshPyramid, WideLinear
from dsgnet.nn import sparse_matmul as csr


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_compiled_product_is_scipy_s_bit_for_bit(dtype):
    pyramid = MeshPyramid()
    rng = np.random.default_rng(0)
    for op in (pyramid.unpool, pyramid.pool, pyramid.roundtrip):
        A = op.matrix.astype(dtype)
        xi = rng.standard_normal((A.shape[1], 37 * 9)).astype(dtype)
        got = csr.csr_matmul(A, xi)
        assert got.dtype == dtype and got.flags.c_contiguous
        assert np.array_equal(got, A @ xi)  # the same sums in the same order
    with csr.scipy_only():
        assert not csr.compiled()
        assert np.array_equal(csr.csr_matmul(A, xi), A @ xi)


def test_the_product_handles_empty_rows_few_columns_and_other_dtypes():
    A = sparse.csr_matrix(np.array([[0.0, 2.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, -1.0]], dtype=np.float32))
    x = np.arange(3 * 20, dtype=np.float32).reshape(3, 20)
    np.testing.assert_array_equal(csr.csr_matmul(A, x), A @ x)  # row 1 is empty: zeros
    np.testing.assert_array_equal(csr.csr_matmul(A, x[:, :2].copy()), A @ x[:, :2])  # few columns: scipy
    np.testing.assert_array_equal(csr.csr_matmul(A, x.astype(np.float64)), A @ x.astype(np.float64))
    with pytest.raises(ValueError, match="3 columns"):
        csr.csr_matmul(A, x[:2].copy())  # the kernel itself does not check bounds


def test_the_sparse_operator_s_gradient_is_unchanged_by_the_kernel():
    pyramid = MeshPyramid()
    x = torch.randn(pyramid.unpool.matrix.shape[1], 5, 9, dtype=torch.float64, requires_grad=True)
    grads = []
    for scipy_only in (True, False):
        x.grad = None
        with csr.scipy_only() if scipy_only else contextlib.nullcontext():
            pyramid.unpool(x).pow(2).sum().backward()
        grads.append(x.grad.clone())
    assert torch.equal(grads[0], grads[1])


def test_wide_linear_multiplies_in_bfloat16_only_for_gradients_with_low_precision():
    torch.manual_seed(0)
    layer = WideLinear(256, 512)
    x = torch.randn(33, 256, requires_grad=True)
    exact = torch.nn.functional.linear(x, layer.weight, layer.bias)
    assert torch.equal(layer(x), exact)  # off by default
    layer.low_precision = True
    low = layer(x)
    assert low.dtype == torch.float32 and not torch.equal(low, exact)
    rel = (low - exact).abs().max() / exact.abs().max()
    assert rel < 1e-2  # bfloat16 rounding: 8 bits of mantissa
    low.sum().backward()
    assert layer.weight.grad.dtype == torch.float32 and x.grad.dtype == torch.float32
    np.testing.assert_allclose(x.grad, layer.weight.sum(0).expand(33, -1).detach(), rtol=2e-2, atol=2e-2)
    with torch.no_grad():
        assert torch.equal(layer(x), exact)  # no gradient, no rounding (code statistics)
    layer.eval()
    assert torch.equal(layer(x), exact)  # evaluation is float32
    assert set(layer.state_dict()) == {"weight", "bias"}  # checkpoints as nn.Linear's
