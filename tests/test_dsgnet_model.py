import json
import os
import shutil

import numpy as np
import pytest
import torch

from acapkit.errors import InputError
from acapkit.shards import open_shards
from dsgnet import recursive as reference
from dsgnet.data import TreeDataset, collate, shape_item
from dsgnet.losses import match_children, matching_cost
from dsgnet.model import PART_TERMS, RECON_TERMS, Config, DSGNet, _pair_parts
from dsgnet.nn import (
    LatentNorm,
    MeshConv,
    MeshPyramid,
    PartDecoder,
    PartEncoder,
    VertexOperator,
    grid_pooling,
    narrow_linear,
    scatter_max,
    unpooled_squared_error,
)
from dsgnet.train.trainer import pair_items


@pytest.fixture(scope="module")
def data(synchair_shards):
    return TreeDataset(synchair_shards, split=None)


def make_model(data, **config):
    torch.manual_seed(0)
    mean, std = data.feature_stats()
    return DSGNet(len(data.vocab), data.vocab.allowed, Config(**config), mean, std, leaf_kind=data.vocab.leaf_kind)


def gradients(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def test_collate_sorts_nodes_by_depth_and_keeps_each_tree(data):
    items = [data[i] for i in range(len(data))]
    b = collate(items)
    assert b.n_nodes == sum(it.n_nodes for it in items)
    assert b.levels[0] == (0, len(items)) and b.levels[-1][1] == b.n_nodes
    for d, (lo, hi) in enumerate(b.levels[1:], start=1):
        parents = b.parent[lo:hi]
        assert ((parents >= b.levels[d - 1][0]) & (parents < b.levels[d - 1][1])).all()
        assert (b.shape[lo:hi] == b.shape[parents]).all()
    assert (b.leaf == (b.part >= 0)).all()
    # each shape's features land where its leaves point
    for s, it in enumerate(items):
        rows = torch.nonzero((b.shape == s) & b.leaf)[:, 0]
        assert len(rows) == len(it.centers)
    # relations join siblings only
    assert (b.parent[b.edges[:, 0]] == b.parent[b.edges[:, 1]]).all()


@pytest.mark.parametrize("edges", [True, False])
def test_batched_path_matches_the_per_shape_reference(data, edges):
    """Losses and gradients of the level-by-level batch equal the node-by-node recursion.

    In float64, so that what is compared is the bookkeeping, not the order of float32 sums
    over a million vertex rows.
    """
    # eval mode: the batch-normalised code means then use running statistics, not the
    # batch's, which the one-shape-at-a-time reference cannot see
    model = make_model(data, edges=edges).double().eval()
    items = [data[i] for i in range(len(data))]
    out = model(collate(items, dtype=torch.float64))
    out["loss"].backward()
    batched = gradients(model)
    model.zero_grad()
    ref = reference.shape_losses(model, items)
    ref["loss"].backward()
    walked = gradients(model)
    for name, value in ref["terms"].items():
        np.testing.assert_allclose(out["terms"][name].item(), value.item(), rtol=1e-5, atol=1e-7, err_msg=name)
    assert batched.keys() == walked.keys()
    for name in walked:
        scale = walked[name].abs().max().item()
        assert (batched[name] - walked[name]).abs().max().item() <= 1e-5 * scale + 1e-8, name
    assert out["terms"]["vertex"] > 0 and out["terms"]["geometry"] > 0
    assert (out["terms"]["edges"] > 0) == edges


def test_the_reference_matches_children_on_its_own():
    """The reference path's matching is its own code: it imports neither the model nor its losses."""
    import ast

    tree = ast.parse(open(reference.__file__).read())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not imported & {"dsgnet.model", "dsgnet.losses"}, imported
    assert reference.TERMS == RECON_TERMS


def test_cycle_terms_reach_both_encoders(data):
    model = make_model(data)
    items = [data[i] for i in range(len(data))]
    noise = torch.randn(len(items), 2, model.config.latent)
    out = model(collate(items), collate(pair_items(items)), noise=noise)
    assert out["terms"]["cycle_code"] > 0 and out["terms"]["cycle_recon"] > 0
    (out["terms"]["cycle_code"]).backward()
    grads = gradients(model)
    # the code term flows back through the re-encoded C into the decoders that made it
    for module in ("part_decoder.", "geom_decoder.", "struct_decoder.labels"):
        assert any(n.startswith(module) and g.abs().sum() > 0 for n, g in grads.items()), module


def test_the_pair_batch_reads_the_batch_s_own_part_targets(data):
    # the cycle scores A' and B' against the batch's parts, reordered, not re-pooled
    model = make_model(data)
    items = [data[i] for i in range(len(data))]
    batch, pair = collate(items), collate(pair_items(items))
    mine = model.part_targets(batch).select(_pair_parts(batch, pair))
    for a, b in zip(mine, model.part_targets(pair)):
        torch.testing.assert_close(a, b)
    noise = torch.randn(len(items), 2, model.config.latent)
    model.eval()  # no running statistics or slot counts updated between the two calls
    with_features = model(batch, pair, noise=noise)["terms"]
    without = model(batch, collate(pair_items(items), features=False), noise=noise)["terms"]
    assert "cycle_recon" in without and with_features == without
    with pytest.raises(ValueError, match="pair batch has"):
        _pair_parts(batch, collate(items[:-1]))


def _cycle_gradients(model, items, term, shape=0):
    """Gradients of one shape's cycle term w.r.t. every shape's codes: ``(dz_s, dz_g)``, each ``(B, latent)``."""
    batch, pair = collate(items), collate(pair_items(items))
    torch.manual_seed(1)
    z_s = torch.randn(len(items), model.config.latent, requires_grad=True)
    z_g = torch.randn(len(items), model.config.latent, requires_grad=True)
    _, trace = model.decode(batch, z_s, z_g)
    terms = model.cycle_terms(batch, pair, trace, z_s, z_g, z_s, z_g)
    return torch.autograd.grad(terms[term][shape], [z_s, z_g], allow_unused=True)


def _touched(grad):
    """Which rows (shapes) of a code gradient are non-zero."""
    return [] if grad is None else torch.nonzero(grad.abs().sum(-1) > 0)[:, 0].tolist()


def test_cycle_mixes_the_structure_of_a_with_the_geometry_of_b(data):
    """Shape 0's cycle reads A = shape 0 and B = shape 1, each for the right half of its code.

    ``cycle_code`` of pair (A, B) decodes ``C = (S_A, G_B)``: it must depend on S_A and
    G_B and on nothing else (it fails if G_A stands in for G_B, S_B for S_A, or the pair
    permutation is the identity). ``cycle_recon`` decodes ``A' = (S_C, G_A)`` and
    ``B' = (S_B, G_C)``: it reads both geometry codes and S_B; A' is scored on its geometry
    alone, which sends no gradient into structure features, so S_C, hence S_A, is not read
    (A''s tree comes from S_C, not yet S_A: its structure terms would fit the decoder to it).
    """
    model = make_model(data).eval()  # running statistics in LatentNorm: each code read on its own
    items = [data[i] for i in range(3)]
    dz_s, dz_g = _cycle_gradients(model, items, "cycle_code")
    assert _touched(dz_s) == [0] and _touched(dz_g) == [1]
    dz_s, dz_g = _cycle_gradients(model, items, "cycle_recon")
    assert _touched(dz_s) == [1] and _touched(dz_g) == [0, 1]


def test_part_vae_first_stage_trains_the_part_vae_alone(data):
    model = make_model(data)
    b = collate([data[0], data[1]])
    out = model(b, parts_only=True)
    assert set(out["terms"]) == set(PART_TERMS) and out["terms"]["part_recon"] > 0
    out["loss"].backward()
    trained = {n.split(".")[0] for n, g in gradients(model).items() if g.abs().sum() > 0}
    assert trained == {"part_encoder", "part_decoder", "part_sampler"}
    full = model(b)["terms"]
    assert set(PART_TERMS) <= set(full) and "exists" in full
    noisy = model(b, part_noise=torch.randn(len(b.centers), model.config.feat))["terms"]["part_recon"]
    assert noisy != full["part_recon"]


def test_a_leaf_kind_label_ends_its_branch(data):
    """Decoding stops at labels the semantics call leaves, whatever the leaf logit says."""
    model = make_model(data).eval()
    with torch.no_grad():  # every slot exists and nothing is a leaf by its logit
        model.struct_decoder.exists.bias.fill_(50.0)
        model.struct_decoder.leaf.bias.fill_(-50.0)
    shapes = model.decode_trees(torch.zeros(2, model.config.latent), torch.zeros(2, model.config.latent),
                                max_depth=4, max_parts=500)  # fmt: skip
    leaf_kind = data.vocab.leaf_kind
    seen = []

    def visit(node):
        seen.append(node["label"])
        if leaf_kind[node["label"]]:
            assert not node["children"], data.vocab.labels[node["label"]]
        for child in node["children"]:
            visit(child)

    for shape in shapes:
        visit(shape["root"])
    assert any(leaf_kind[label] for label in seen)


def test_noise_changes_codes_and_no_noise_is_the_mean(data):
    model = make_model(data)
    b = collate([data[0], data[1]])
    a, again = model(b)["loss"], model(b)["loss"]
    assert a == again
    noisy = model(b, noise=torch.randn(2, 2, model.config.latent))["loss"]
    assert noisy != a


def test_latent_norm_standardises_the_batch_and_keeps_running_statistics():
    def standardised(x, mean, var):
        return ((x - mean) / (var + 1e-5).sqrt()).detach()

    norm = LatentNorm(3)
    x = torch.tensor([[1.0, 10.0, -5.0], [1.1, 30.0, -5.0], [0.9, 20.0, -4.0]], requires_grad=True)
    mean, var = x.mean(0), x.var(0, unbiased=False)
    y = norm(x)
    np.testing.assert_allclose(y.mean(0).detach(), 0.0, atol=1e-6)
    np.testing.assert_allclose(y.var(0, unbiased=False).detach(), 1.0, atol=3e-3)  # small spreads become unit ones
    np.testing.assert_allclose(norm.running_mean, 0.1 * mean.detach(), rtol=1e-6)
    # the cycle's re-encoded codes: the last batch's statistics
    np.testing.assert_allclose(norm(x[:2] * 3, reuse_batch_stats=True).detach(), standardised(x[:2] * 3, mean, var),
                               rtol=1e-5)  # fmt: skip
    y[:, 0].sum().backward()  # the gradient runs through the batch statistics: a common shift changes nothing
    np.testing.assert_allclose(x.grad[:, 0].sum().item(), 0.0, atol=1e-5)
    norm.eval()
    np.testing.assert_allclose(norm(x).detach(), standardised(x, norm.running_mean, norm.running_var))
    one_row = LatentNorm(3).train()(x[:1]).detach()  # a batch of one: the running statistics
    np.testing.assert_allclose(one_row, standardised(x[:1], torch.zeros(3), torch.ones(3)))


def test_pooling_interpolates_linear_fields_exactly():
    from acapkit.geometry.template import box_mesh, get_template

    down, up = grid_pooling()
    fine, coarse = get_template().vertices, box_mesh(15)[0]
    np.testing.assert_allclose(up @ coarse, fine, atol=1e-12)
    np.testing.assert_allclose(np.asarray(down.sum(axis=1)).ravel(), 1.0)
    # the torch operator on vertex-major features, with its gradient
    op = VertexOperator(up)
    x = torch.tensor(np.stack([coarse, 2 * coarse], axis=1), requires_grad=True)  # (Vc, 2, 3)
    y = op(x)
    np.testing.assert_allclose(y.detach().numpy()[:, 1], 2 * fine, atol=1e-12)
    y.sum().backward()
    np.testing.assert_allclose(x.grad.numpy()[:, 0, 0], np.asarray(up.sum(axis=0)).ravel(), atol=1e-12)


def test_fused_resolution_changes_equal_the_plain_convolution():
    torch.manual_seed(0)
    pyramid = MeshPyramid()
    down, up = (VertexOperator(m) for m in grid_pooling())
    conv = MeshConv(9, 8, pyramid.fine).double()
    x = torch.randn(5402, 3, 9, dtype=torch.float64)
    # pooled: the convolution averaged onto the coarse vertices
    torch.testing.assert_close(conv.pooled(x, pyramid.pool), down(conv(x)))
    # unpooled: the convolution of interpolated coarse features, with the same gradients
    out = MeshConv(8, 9, pyramid.fine).double()
    h = torch.randn(1352, 3, 8, dtype=torch.float64, requires_grad=True)
    fused, plain = out.unpooled(h, pyramid.unpool), out(up(h))
    torch.testing.assert_close(fused, plain)
    g = torch.randn_like(plain)
    grads = [torch.autograd.grad(y, [h, out.own.weight, out.neighbors.weight], g) for y in (fused, plain)]
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_pooled_decode_re_encodes_as_the_full_resolution_one():
    # the cycle re-encodes decoded parts through pool(unpool(.)) as one operator
    torch.manual_seed(0)
    pyramid = MeshPyramid()
    dec, enc = PartDecoder(pyramid, 16, 32).double(), PartEncoder(pyramid, 16, 32).double()
    feat = torch.randn(3, 32, dtype=torch.float64, requires_grad=True)
    cond = torch.randn(3, 16, dtype=torch.float64)
    X, c = dec(feat, cond)
    pooled, c2 = dec(feat, cond, output="pooled")
    assert X.shape == (5402, 3, 9) and pooled.shape == (2 * 1352, 3, 9)
    torch.testing.assert_close(pooled, pyramid.pool(X))
    coarse, _ = dec(feat, cond, output="coarse")
    torch.testing.assert_close(pyramid.unpool(coarse), X)
    plain, fused = enc(X, c, cond), enc(pooled, c2, cond, pooled=True)
    torch.testing.assert_close(fused, plain)
    g = torch.randn_like(plain)
    for a, b in zip(*(torch.autograd.grad(y, [feat, dec.conv2.own.weight], g) for y in (fused, plain))):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("rows, bias", [(1352 * 3, True), (1352 * 3, False), (7, True)])
def test_narrow_linear_is_the_linear_layer(rows, bias):
    torch.manual_seed(0)
    layer = torch.nn.Linear(9, 8, bias=bias).double()
    x = torch.randn(rows, 9, dtype=torch.float64, requires_grad=True)
    fast, plain = narrow_linear(layer, x.reshape(-1, 1, 9)).reshape(rows, 8), layer(x)
    torch.testing.assert_close(fast, plain)
    params = [x, *layer.parameters()]
    for a, b in zip(torch.autograd.grad(fast.sum(), params), torch.autograd.grad((plain).sum(), params)):
        torch.testing.assert_close(a, b)


def test_scatter_max_matches_scatter_reduce_with_ties_and_empty_groups():
    torch.manual_seed(0)
    values = torch.randn(40, 5, dtype=torch.float64)
    index = torch.randint(0, 6, (40,))
    index[index == 4] = 0  # group 4 empty
    values[3], index[3] = values[2], index[2]  # a tie
    values = values.requires_grad_()
    ours = scatter_max(values, index[:, None].expand(-1, 3)[:, 0], 6)  # strided index, as edge columns are
    torch_ = values.new_zeros(6, 5).scatter_reduce(0, index[:, None].expand(-1, 5), values, "amax", include_self=False)
    torch.testing.assert_close(ours, torch_)
    assert (ours[4] == 0).all()
    g = torch.randn(6, 5, dtype=torch.float64)
    torch.testing.assert_close(torch.autograd.grad(ours, values, g)[0], torch.autograd.grad(torch_, values, g)[0])


def test_unpooled_squared_error_scores_the_unpooled_features_without_them():
    torch.manual_seed(0)
    pyramid = MeshPyramid()
    a = torch.randn(2 * 1352, 4, 9, dtype=torch.float64, requires_grad=True)
    f = torch.randn(5402, 4, 9, dtype=torch.float64)
    targets = pyramid.targets(f)
    torch.testing.assert_close(targets.pooled, pyramid.pool(f))
    torch.testing.assert_close(targets.energy, f.pow(2).sum((0, 2)))
    parts = torch.tensor([3, 1])
    error, picked = unpooled_squared_error(a, targets, pyramid, parts)
    plain = (pyramid.unpool(a) - f).pow(2).mean((0, 2))
    torch.testing.assert_close(error, plain)
    torch.testing.assert_close(picked, a[:, [3, 1]])
    # one gradient for both uses of a, as autograd's through the full-resolution features
    g, gp = torch.randn(4, dtype=torch.float64), torch.randn(2 * 1352, 2, 9, dtype=torch.float64)
    expected = torch.autograd.grad((plain * g).sum() + (a.index_select(1, parts) * gp).sum(), a)[0]
    torch.testing.assert_close(torch.autograd.grad((error * g).sum() + (picked * gp).sum(), a)[0], expected)
    # float32, a close fit (error 1e-4 of the features' mean square): what the cancellation costs
    a32 = a.detach().float()
    f32 = pyramid.unpool(a32) + 1e-2 * torch.randn(5402, 4, 9) * pyramid.unpool(a32).pow(2).mean().sqrt()
    error32 = unpooled_squared_error(a32, pyramid.targets(f32), pyramid)[0].double()
    plain32 = (pyramid.unpool(a32) - f32).double().pow(2).mean((0, 2))
    assert ((error32 - plain32).abs() / plain32).max() < 1e-3  # 1e-4 here (float32 sums: 2e-3)


# -- bad input, caught before training ----------------------------------------------------


def copy_shards(src, dst):
    shutil.copytree(src, dst)
    return os.path.join(dst, "manifest.json")


def edit_manifest(path, change):
    manifest = json.load(open(path))
    change(manifest)
    json.dump(manifest, open(path, "w"))


def test_other_template_or_newer_format_is_refused(synchair_shards, tmp_path):
    m = copy_shards(synchair_shards, tmp_path / "a")
    edit_manifest(m, lambda d: d.update(template_sha256="0" * 64))
    with pytest.raises(InputError, match="template"):
        TreeDataset(str(tmp_path / "a"))
    m = copy_shards(synchair_shards, tmp_path / "b")
    edit_manifest(m, lambda d: d.update(format_version="2.0"))
    with pytest.raises(InputError, match="newer"):
        TreeDataset(str(tmp_path / "b"))


def test_empty_split_is_refused(synchair_shards, tmp_path):
    m = copy_shards(synchair_shards, tmp_path / "c")
    edit_manifest(m, lambda d: d.update(split={k: "train" for k in d["split"]}))
    with pytest.raises(InputError, match="'test' split is empty"):
        TreeDataset(str(tmp_path / "c"), split="test")


def test_too_many_children_and_unknown_labels_are_refused(data):
    rec = open_shards(data.path).get(data.ids[0], features=False, vertices=False)
    tree = json.loads(json.dumps(rec.tree))
    base = next(c for c in tree["children"] if c.get("children"))
    base["children"] = base["children"] * 11
    rec.tree = tree
    with pytest.raises(InputError, match=f"shape {rec.shape_id}: .* children; the model takes at most 10"):
        shape_item(rec, data.vocab)
    rec.tree = {**open_shards(data.path).get(data.ids[0], features=False, vertices=False).tree, "label": "sofa"}
    with pytest.raises(InputError, match="labels outside the semantics"):
        shape_item(rec, data.vocab)


@pytest.mark.parametrize("slot_labels", [True, False])
def test_geometry_slots_know_what_the_structure_decoder_made_of_them(data, slot_labels):
    """Dec_RvG reads each slot's existence and label from Dec_RvS (config.slot_labels), so one
    geometry code decodes by part kind: other structure predictions, other geometry slots."""
    model = make_model(data, feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(4, 2),
                       slot_labels=slot_labels)  # fmt: skip
    fs, fg = torch.randn(1, 32), torch.randn(1, 32)
    root = torch.tensor([int(data[0].label[0])])
    sd = model.struct_decoder(fs)
    swapped = dict(sd, labels=sd["labels"].roll(1, dims=1), exists=-sd["exists"], edge_list=sd["edge_list"][:0])
    same = dict(sd, edge_list=sd["edge_list"][:0])
    a = model.decode_geometry_slots(fg, same, root)["children"]
    b = model.decode_geometry_slots(fg, swapped, root)["children"]
    assert torch.equal(a, b) != slot_labels


@pytest.mark.parametrize("match_scores", [1.0, 0.0])
def test_a_slot_that_claims_a_child_keeps_it_when_boxes_tie(data, match_scores):
    """Two slots with the same box: the one whose existence and label say "this child" is
    matched (config.match_scores); on boxes alone the tie goes to the lower slot."""
    model = make_model(data, feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(4, 2),
                       match_scores=match_scores)  # fmt: skip
    K, n_labels = model.config.max_children, model.n_labels
    parent = int(data[0].label[0])
    child = int(torch.nonzero(model.allowed[parent])[0, 0])
    pts = torch.zeros(1, K, 26, 3)
    pts[0, 2:] = 5.0  # slots 0 and 1 are the near ones, and equal
    exists, labels = torch.full((1, K), -3.0), torch.zeros(1, K, n_labels)
    exists[0, 1], labels[0, 1, child] = 4.0, 6.0
    sd = {"exists": exists, "labels": labels}
    cost = matching_cost(model, sd, pts, torch.zeros(1, 26, 3), torch.tensor([child]), torch.tensor([parent]),
                         torch.zeros(1, dtype=torch.long))  # fmt: skip
    slot = match_children(cost, torch.zeros(1, dtype=torch.long))
    assert int(slot[0]) == (1 if match_scores else 0)
    assert cost[0, 1] < cost[0, 2]  # the box still counts: far slots lose whatever they claim


def test_a_label_keeps_the_slot_it_took_before_across_structures(data):
    """config.slot_prior: matches are counted per (parent label, child label) while
    training, and a tie goes to the slot that label took before, whatever the shape."""
    model = make_model(data, feat=32, hidden=32, latent=16, part_hidden=32, part_channels=(4, 2),
                       match_scores=0.0, slot_prior=1.0, cycle=False)  # fmt: skip
    K = model.config.max_children
    parent = int(data[0].label[0])
    child = int(torch.nonzero(model.allowed[parent])[0, 0])
    model.count_slots(torch.tensor([parent] * 3), torch.tensor([child] * 3), torch.tensor([4, 4, 7]))
    assert model.slot_counts[parent, child].tolist() == [1, 1, 1, 1, 3, 1, 1, 2, 1, 1]
    pts = torch.zeros(1, K, 26, 3)  # every slot's box the same: only the history decides
    sd = {"exists": torch.zeros(1, K), "labels": torch.zeros(1, K, model.n_labels)}
    cost = matching_cost(model, sd, pts, torch.zeros(1, 26, 3), torch.tensor([child]), torch.tensor([parent]),
                         torch.zeros(1, dtype=torch.long))  # fmt: skip
    assert int(match_children(cost, torch.zeros(1, dtype=torch.long))[0]) == 4
    # a training step counts every matched child once per decode; evaluation counts none
    items = [data[i] for i in range(4)]
    before = float(model.slot_counts.sum())
    model.eval()
    model(collate(items, 0))
    assert float(model.slot_counts.sum()) == before
    model.train()
    model(collate(items, 0))
    assert float(model.slot_counts.sum()) - before == sum(len(it.label) - 1 for it in items)
