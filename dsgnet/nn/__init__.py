"""DSG-Net's building blocks, one module per network.

Every block works on flat batches (rows of nodes plus index tensors), so the same code
serves one parent at a time (the per-shape reference path) and all parents of a depth
across a batch (the fast path).

- :mod:`~dsgnet.nn.blocks`: the activation, the Gaussian KL, boxes as points, point Chamfer;
- :mod:`~dsgnet.nn.fast_linear`: linear layers fast on the CPU (narrow ones paired, wide ones in bfloat16);
- :mod:`~dsgnet.nn.pyramid`: the template's sparse operators (:class:`MeshPyramid`) and the
  part VAE's squared error at the coarse vertices;
- :mod:`~dsgnet.nn.part_vae`: mesh convolution and the conditional part VAE (Enc_PG, Dec_PG);
- :mod:`~dsgnet.nn.message_passing`: edge-conditioned messages, max-aggregated;
- :mod:`~dsgnet.nn.child_encoder`: Enc_RvS / Enc_RvG, children to parent;
- :mod:`~dsgnet.nn.child_decoder`: Dec_RvS / Dec_RvG, parent to child slots;
- :mod:`~dsgnet.nn.box_head`: a node's box from its two codes;
- :mod:`~dsgnet.nn.sampler`: the root codes' Gaussian sampler and its batch normalisation;
- :mod:`~dsgnet.nn.acap_decode`, :mod:`~dsgnet.nn.sparse_matmul`: the differentiable ACAP
  decode and the compiled sparse product under it.

The names callers use are re-exported here.
"""

from dsgnet.nn.blocks import SLOPE, act, box_points, kl_divergence, point_chamfer
from dsgnet.nn.box_head import BoxHead
from dsgnet.nn.child_decoder import ChildDecoder, predicted_edges
from dsgnet.nn.child_encoder import ChildEncoder
from dsgnet.nn.fast_linear import WideLinear, narrow_linear, native_bfloat16
from dsgnet.nn.message_passing import both_directions, message_pass, scatter_max
from dsgnet.nn.part_vae import MeshConv, PartDecoder, PartEncoder
from dsgnet.nn.pyramid import (
    MeshPyramid,
    PartTargets,
    VertexOperator,
    grid_pooling,
    mesh_mean_operator,
    unpooled_squared_error,
)
from dsgnet.nn.sampler import LatentNorm, Sampler, world_size

__all__ = [
    "SLOPE", "act", "box_points", "kl_divergence", "point_chamfer", "BoxHead", "ChildDecoder", "predicted_edges",
    "ChildEncoder", "WideLinear", "narrow_linear", "native_bfloat16", "both_directions", "message_pass",
    "scatter_max", "MeshConv", "PartDecoder", "PartEncoder", "MeshPyramid", "PartTargets", "VertexOperator",
    "grid_pooling", "mesh_mean_operator", "unpooled_squared_error", "LatentNorm", "Sampler", "world_size",
]  # fmt: skip
